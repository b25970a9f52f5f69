"""Display names and the paper's order for methods (the registry's) and tasks.

The MLflow tags carry registry method names and OGBench dataset ids; tables and plots show the names the
paper uses, in the paper's order. Anything not listed here keeps its raw name and sorts after the known
ones, so a new method or task still shows up.
"""

from __future__ import annotations

from hiqc.registry import METHODS

METHOD_DISPLAY_NAMES: dict[str, str] = {name: method.paper_name for name, method in METHODS.items()}

ENV_DISPLAY_NAMES: dict[str, str] = {
    "antmaze-large-navigate-v0": "antmaze-large",
    "antmaze-giant-navigate-v0": "antmaze-giant",
    "humanoidmaze-large-navigate-v0": "humanoid-large",
    "humanoidmaze-giant-navigate-v0": "humanoid-giant",
    "pointmaze-large-navigate-v0": "pointmaze-large",
    "pointmaze-giant-navigate-v0": "pointmaze-giant",
    "cube-triple-play-v0": "cube-triple",
    "puzzle-4x6-play-v0": "puzzle-4x6",
    "scene-play-v0": "scene-play",
}

AXIS_DISPLAY_NAMES: dict[str, str] = {
    "chunk_size": "chunk size k",
    "subgoal_steps": "subgoal steps c",
}


def method_name(method: str) -> str:
    return METHOD_DISPLAY_NAMES.get(method, method)


def env_name(env: str) -> str:
    return ENV_DISPLAY_NAMES.get(env, env)


def axis_name(axis: str) -> str:
    return AXIS_DISPLAY_NAMES.get(axis, axis)


def method_sort_key(method: str) -> tuple[int, str]:
    order = list(METHOD_DISPLAY_NAMES)
    return (order.index(method), "") if method in order else (len(order), method)


def env_sort_key(env: str) -> tuple[int, str]:
    order = list(ENV_DISPLAY_NAMES)
    return (order.index(env), "") if env in order else (len(order), env)
