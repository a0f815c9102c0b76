"""Two-column road-profile reader: formats accepted and errors that name file, line and value."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from roadstream.io.profile import ProfileError, parse_profile, read_profile

DATA = Path(__file__).resolve().parents[1] / "data"


def test_reads_the_real_profile() -> None:
    d, y = read_profile(DATA.parent.parent / "roadstream" / "data" / "real_profile_1.txt")
    assert d.size == y.size == 2177
    assert d[0] == 478.0 and d[-1] == 1022.0
    assert np.allclose(np.diff(d), 0.25)
    assert y[0] == pytest.approx(583.1370)


@pytest.mark.parametrize(
    "text",
    [
        "0 0.001\n0.25 0.002\n0.5 0.003\n",
        "0,0.001\n0.25,0.002\n0.5,0.003\n",
        "0;0.001\r\n0.25;0.002\r\n0.5;0.003\r\n",
        "# profile\n# units m\ndistance_m, elevation_m\n\n0\t0.001  # first\n0.25 , 0.002\n0.5 0.003\n",
        "x y\n0 1e-3\n0.25 2E-3\n0.5 +3e-3\n",
    ],
)
def test_accepted_formats(text: str, tmp_path: Path) -> None:
    p = tmp_path / "p.csv"
    p.write_text(text)
    d, y = read_profile(p)
    assert d.tolist() == [0.0, 0.25, 0.5]
    np.testing.assert_allclose(y, [0.001, 0.002, 0.003])


@pytest.mark.parametrize(
    ("text", "line", "value"),
    [
        ("0 0\n0.25 abc\n0.5 0\n", 2, "'abc'"),
        ("d e\n0 0\n0.25 0\n0.5 x1\n", 4, "'x1'"),
        ("0 0\n1 0\n0.5 0\n", 3, "'0.5'"),  # distance goes back
        ("0 0\n1 0\n1 0\n", 3, "'1'"),  # distance repeats
        ("0 0\n1 nan\n2 0\n", 2, "'nan'"),
        ("0 0\ninf 0\n2 0\n", 2, "'inf'"),
        ("0 0\n1 0 7\n2 0\n", 2, "got 3"),
        ("0 0\n1\n2 0\n", 2, "got 1"),
        ("0 0\nd e\n", 2, "'d'"),  # a header is allowed only before the data
    ],
)
def test_malformed_file_names_file_line_and_value(text: str, line: int, value: str, tmp_path: Path) -> None:
    p = tmp_path / "bad.txt"
    p.write_text(text)
    with pytest.raises(ProfileError) as err:
        read_profile(p)
    msg = str(err.value)
    assert f"{p}:{line}:" in msg and value in msg, msg
    assert isinstance(err.value, ValueError)


@pytest.mark.parametrize("text", ["", "# nothing\n", "distance elevation\n0 0\n"])
def test_fewer_than_two_rows(text: str, tmp_path: Path) -> None:
    p = tmp_path / "short.txt"
    p.write_text(text)
    with pytest.raises(ProfileError, match=r"short\.txt: a profile needs at least 2 rows"):
        read_profile(p)


def test_missing_or_binary_file_is_a_profile_error(tmp_path: Path) -> None:
    with pytest.raises(ProfileError, match="nope.txt: cannot read profile"):
        read_profile(tmp_path / "nope.txt")
    b = tmp_path / "bin.dat"
    b.write_bytes(b"\xff\xfe\x00\x81")
    with pytest.raises(ProfileError, match="bin.dat"):
        read_profile(b)


def test_parse_profile_names_its_source() -> None:
    with pytest.raises(ProfileError, match=r"^upload:2: elevation '\?' is not a number$"):
        parse_profile("0 0\n1 ?\n", source="upload")
