"""Bytes for a teacher's ``state_dict``, without pickle.

The state is a tree of dicts, lists, plain values and numpy arrays. It is written as an
``.npz`` archive: every array is an entry of its own, and the tree, with each array
replaced by a reference, is a JSON document stored beside them. ``allow_pickle=False``
on load means a stored state can never execute code.
"""

from __future__ import annotations

import io
import json
from typing import Any

import numpy as np

__all__ = ["decode_state", "encode_state"]

_TREE = "__tree__"
_REF = "__array__"


def encode_state(state: dict[str, Any]) -> bytes:
    arrays: dict[str, np.ndarray] = {}

    def strip(node: Any) -> Any:
        if isinstance(node, np.ndarray):
            key = f"a{len(arrays)}"
            arrays[key] = node
            return {_REF: key}
        if isinstance(node, dict):
            return {str(k): strip(v) for k, v in node.items()}
        if isinstance(node, list | tuple):
            return [strip(v) for v in node]
        if isinstance(node, np.generic):
            return node.item()
        return node

    tree = json.dumps(strip(state)).encode()
    buffer = io.BytesIO()
    arrays[_TREE] = np.frombuffer(tree, dtype=np.uint8)
    np.savez(buffer, allow_pickle=False, **arrays)
    return buffer.getvalue()


def decode_state(data: bytes) -> dict[str, Any]:
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as archive:
            arrays = {key: archive[key] for key in archive.files}
    except (OSError, ValueError) as error:
        raise ValueError(f"not an encoded teacher state: {error}") from None
    if _TREE not in arrays:
        raise ValueError("not an encoded teacher state: the state tree is missing")
    tree = json.loads(arrays.pop(_TREE).tobytes())

    def restore(node: Any) -> Any:
        if isinstance(node, dict):
            if set(node) == {_REF}:
                return arrays[node[_REF]]
            return {k: restore(v) for k, v in node.items()}
        if isinstance(node, list):
            return [restore(v) for v in node]
        return node

    result = restore(tree)
    if not isinstance(result, dict):
        raise ValueError("not an encoded teacher state: the tree is not a dict")
    return result
