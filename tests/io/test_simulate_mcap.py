import json
import subprocess
import sys

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from roadstream.io.drive_mcap import TOPICS, write_drive
from roadstream.io.mcap_io import read_columns
from roadstream.scenarios import get_scenario, simulate


def test_simulated_mcap_reads_back_topic_by_topic(tmp_path) -> None:
    drive = simulate(get_scenario("P2"), seed=1, duration_s=3.0)
    path = tmp_path / "p2.mcap"
    write_drive(drive, path)
    counts: dict[str, int] = {}
    last_t = -1
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        schemas = {s.id: s for s in summary.schemas.values()}
        for schema, channel, message in reader.iter_messages():
            assert channel.topic in TOPICS
            assert schema.name == TOPICS[channel.topic] and schema.encoding == "jsonschema"
            assert channel.message_encoding == "json"
            jsonschema.validate(json.loads(message.data), json.loads(schemas[channel.schema_id].data))
            assert message.log_time >= last_t  # written in log_time order
            last_t = message.log_time
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    assert counts == {"/vehicle/suspension": 301, "/truth/road": 301, "/vehicle/speed": 151, "/vehicle/gps": 31}
    cols = read_columns(path, "/vehicle/suspension")
    assert np.array_equal(cols["t_ns"], drive.t_ns)
    assert np.array_equal(cols["acc_sprung"], drive.suspension["acc_sprung"])  # exact float round trip
    truth = read_columns(path, "/truth/road")
    assert np.array_equal(truth["elevation"], drive.truth["elevation"])


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "roadstream", *args], capture_output=True, text=True, timeout=120)


def test_cli_simulate_writes_the_contract(tmp_path) -> None:
    out = tmp_path / "x.mcap"
    r = _cli("simulate", "--scenario", "P1", "--out", str(out), "--seed", "3", "--duration", "2")
    assert r.returncode == 0, r.stderr
    assert read_columns(out, "/vehicle/suspension")["t_ns"].size == 201


@pytest.mark.parametrize("args, needle", [
    (["simulate", "--scenario", "P9", "--out", "x.mcap"], "'P9'"),
    (["simulate", "--route", "Z:100", "--out", "x.mcap"], "'Z'"),
    (["simulate", "--route", "A:-100", "--out", "x.mcap"], "-100"),
    (["simulate", "--speed", "-5", "--out", "x.mcap"], "-5"),
])
def test_cli_bad_input_is_a_clear_error(tmp_path, args, needle) -> None:
    r = _cli(*args)
    assert r.returncode == 2
    assert needle in r.stderr
    assert "Traceback" not in r.stderr
