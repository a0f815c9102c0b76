"""The paper's BP network baseline (Qian et al. 2024, Table 4): a static MLP, no output feedback.

Same inputs as the NARX without the fed-back output, same 15 logsig hidden units, linear
output, same target (road high-passed in time, one sample late) and the same
Levenberg-Marquardt training (tools/train_narx.py):

    x_k = [a_s(k), a_s(k-1), a_s(k-2), a_u(k), a_u(k-1), a_u(k-2)]   (normalised)
    y_k = W2 . logsig(W1 x_k + b1) + b2

Without feedback the net cannot integrate the accelerations, so it misses the long
wavelengths: it is the baseline the NARX is judged against. The kernel is the NARX kernel
with n_feedback = 0 (state: the acceleration delay lines), so chunked == one pass.

>>> m = load_bp_model()
>>> s, y = bp_run(m, bp_init_state(m), np.zeros(5), np.zeros(5))
>>> y.shape
(5,)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from roadstream.kernels.narx import NarxError, NarxModel, NarxState, load_model, narx_init_state, narx_run

__all__ = ["load_bp_model", "bp_init_state", "bp_run", "DEFAULT_BP_MODEL"]

DEFAULT_BP_MODEL = "bp_v1.json"


def load_bp_model(path: str | Path | None = None) -> NarxModel:
    """Load the BP model; default: the shipped ``roadstream/models/bp_v1.json``."""
    if path is None:
        from importlib import resources

        with resources.as_file(resources.files("roadstream") / "models" / DEFAULT_BP_MODEL) as p:
            m = load_model(p)
    else:
        m = load_model(path)
    if m.n_feedback != 0:
        raise NarxError(f"BP model: expected n_feedback 0, got {m.n_feedback}")
    return m


def bp_init_state(model: NarxModel) -> NarxState:
    return narx_init_state(model)


def bp_run(model: NarxModel, state: NarxState, acc_sprung: np.ndarray,
           acc_unsprung: np.ndarray) -> tuple[NarxState, np.ndarray]:
    """Static MLP over a chunk. y[k] estimates the high-passed road at t_k - model.delay_samples * dt."""
    return narx_run(model, state, acc_sprung, acc_unsprung)
