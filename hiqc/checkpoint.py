"""Checkpoints of a train state: one msgpack file written atomically, so a crash never leaves a
checkpoint that looks complete. Restoring gives back the exact state (parameters, optimizer moments,
targets, RNG key and step), so training continues with exactly the losses it would have had."""

from __future__ import annotations

import json
import os
from pathlib import Path

import flax.serialization
import jax
import numpy as np

CHECKPOINT_NAME = "checkpoint.msgpack"


def save(directory: str | Path, state, meta: dict) -> Path:
    """Write `state` (a pytree) and `meta` (JSON) into `directory`; returns the checkpoint path."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    host_state = jax.tree_util.tree_map(np.asarray, jax.device_get(state))
    path = directory / CHECKPOINT_NAME
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(flax.serialization.to_bytes(host_state))
    meta_tmp = directory / "checkpoint.json.tmp"
    meta_tmp.write_text(json.dumps(meta, sort_keys=True))
    os.replace(tmp, path)
    os.replace(meta_tmp, directory / "checkpoint.json")
    return path


def exists(directory: str | Path) -> bool:
    directory = Path(directory)
    return (directory / CHECKPOINT_NAME).exists() and (directory / "checkpoint.json").exists()


def read_meta(directory: str | Path) -> dict:
    return json.loads((Path(directory) / "checkpoint.json").read_text())


def restore(directory: str | Path, template):
    """(state, meta) from `directory`, with `template` giving the pytree structure."""
    state = flax.serialization.from_bytes(template, (Path(directory) / CHECKPOINT_NAME).read_bytes())
    return jax.tree_util.tree_map(jax.numpy.asarray, state), read_meta(directory)
