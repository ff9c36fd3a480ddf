"""`rodfeed sign-model`: a model file signed in place with the authority's key."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from compensation.model_file import (
    MAX_MODEL_BYTES,
    sign_model_text,
)
from compensation.signing import SigningKey
from drivers.files import write_atomic
from gateway.shared.inputs import read_input


def sign_model(model_path: Path, key: SigningKey) -> dict[str, Any]:
    """`rodfeed sign-model`: the model file signed in place, atomically (its other
    content as it was; a signature it had is replaced)."""
    text = read_input(model_path, MAX_MODEL_BYTES)
    write_atomic(model_path, sign_model_text(text, key, str(model_path)))
    return {"model": str(model_path), "signature": {"scheme": "ed25519", "key_id": key.id}}
