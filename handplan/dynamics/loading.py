"""`load_model`: a saved model of any kind (learned, the simulator, transferred), from its file.

    from handplan.dynamics import load_model
    m = load_model("models/cyl35_nn.npz")
"""

from __future__ import annotations

from pathlib import Path

from handplan.data.header_npz import check_finite, read_header_npz
from handplan.dynamics.learned import LearnedModel
from handplan.dynamics.model import TransitionModel
from handplan.dynamics.model_files import MODEL_FORMAT, MODEL_VERSION
from handplan.dynamics.sim_model import SimModel
from handplan.dynamics.transfer import TransferredModel
from handplan.errors import InputError

#: every saved model kind, by the `kind` its header names
MODEL_KINDS = {"learned": LearnedModel, "sim": SimModel, TransferredModel.kind: TransferredModel}



def load_model(path) -> TransitionModel:
    """Load any saved model kind; a clear one-line error for anything else."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, None, "model file not found")
    header, arrays = read_header_npz(path, "handplan model")
    # infinite only as a box bound (`f_low`, `map/high`...): an open side
    check_finite(arrays, str(path), infinite_ok=("low", "high"))
    if header.get("format") != MODEL_FORMAT:
        raise InputError(path, "format", f"expected {MODEL_FORMAT!r}, got {header.get('format')!r}")
    if header.get("version") != MODEL_VERSION:
        raise InputError(path, "version", f"this handplan reads model format version {MODEL_VERSION}, "
                                          f"the file has {header.get('version')!r}")
    kind = header.get("kind")
    if kind not in MODEL_KINDS:
        raise InputError(path, "kind", f"unknown model kind {kind!r}; expected one of {', '.join(MODEL_KINDS)}")
    try:
        return MODEL_KINDS[kind].from_saved(header, arrays, str(path))
    except (KeyError, ValueError, TypeError, IndexError) as exc:  # a kind's loader met a field it did not check
        raise InputError(path, None, f"not a valid {kind} model ({type(exc).__name__}: {exc})") from None
