"""What the agents did: the pictures of a maze run's final evaluation (`hiqc.episode_paths`), one per
task, read from the run's `episode_paths/` artifacts for the report, from seed 0 of each method and
environment.

A FINISHED run's pictures never change, so they are kept beside the results cache (`pictures/<run id>/`)
and read from the store once; a run found to have none is remembered too. A cached picture that is no
whole PNG is ignored and read again.
"""

from __future__ import annotations

import base64
import html
import os
import re
import shutil
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from dashboards.names import env_name
from hiqc.episode_paths import is_maze
from hiqc.schema import PATHS_ARTIFACT
from orchestration.embedded_tracking import run_artifact

PICTURE_SEED = 0
PICTURES_DIR = "pictures"
NONE_MARKER = "none"  # in a run's cache folder: the run has no pictures
PICTURE_NAME = re.compile(r"task(\d+)\.png")
FETCH_THREADS = 8
PNG_START, PNG_END = b"\x89PNG\r\n\x1a\n", b"IEND\xaeB`\x82"
DISPLAY_HEIGHT_PX = 150

Pictures = dict[int, bytes]  # task -> PNG


def picture_runs(records) -> list:
    """The runs whose pictures the report shows: FINISHED maze runs of seed 0."""
    return [r for r in records if r.status == "FINISHED" and r.seed == PICTURE_SEED and is_maze(r.env)]


def load_pictures(client, uri: str, records, cache_dir: Path | None) -> dict[str, Pictures]:
    """The pictures of each run of `picture_runs(records)` that has them, by run id."""
    cache = None if cache_dir is None else Path(cache_dir) / PICTURES_DIR

    def pictures_of(record) -> Pictures:
        cached = _cached(cache, record.run_id)
        if cached is not None:
            return cached
        with tempfile.TemporaryDirectory(prefix="hiqc-pictures-") as tmp:
            directory = run_artifact(client, uri, record.run_id, PATHS_ARTIFACT, Path(tmp))
            pictures = {} if directory is None else _read(directory)
            _keep(cache, record.run_id, pictures)
        return pictures

    runs = picture_runs(records)
    with ThreadPoolExecutor(max_workers=FETCH_THREADS) as pool:
        found = list(pool.map(pictures_of, runs))
    return {record.run_id: pictures for record, pictures in zip(runs, found) if pictures}


def _read(directory: Path) -> Pictures:
    pictures = {}
    for path in directory.iterdir():
        match = PICTURE_NAME.fullmatch(path.name)
        if match:
            pictures[int(match.group(1))] = path.read_bytes()
    return pictures


def _whole_png(data: bytes) -> bool:
    return data.startswith(PNG_START) and data.endswith(PNG_END)


def _cached(cache: Path | None, run_id: str) -> Pictures | None:
    folder = None if cache is None else cache / run_id
    if folder is None or not folder.is_dir():
        return None
    if (folder / NONE_MARKER).is_file():
        return {}
    pictures = _read(folder)
    return pictures if pictures and all(_whole_png(png) for png in pictures.values()) else None


def _keep(cache: Path | None, run_id: str, pictures: Pictures) -> None:
    """Write a run's cache folder whole, then rename it into place over any damaged one."""
    if cache is None:
        return
    cache.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{run_id}-", dir=cache))
    for task, png in pictures.items():
        (staging / f"task{task}.png").write_bytes(png)
    if not pictures:
        (staging / NONE_MARKER).touch()
    shutil.rmtree(cache / run_id, ignore_errors=True)
    os.replace(staging, cache / run_id)


def pictures_html(sweep, table) -> str:
    """The report's section: for each maze environment of `table`, one row per column with the pictures
    of its seed-0 run, task by task; notes for the environments and runs that have none."""
    runs = {(r.method, r.variant, r.env): r for r in sweep.runs if r.seed == PICTURE_SEED}
    parts, missing = [], []
    for env in (env for env in table.envs if is_maze(env)):
        rows = []
        for column in table.columns:
            if table.cell(env, column) is None:
                continue
            run = runs.get((column.method, column.variant, env))
            pictures = sweep.pictures.get(run.run_id, {}) if run is not None else {}
            if not pictures:
                missing.append(f"{column.label} on {env_name(env)}")
                continue
            alt = f"{column.label}, {env_name(env)}, task"
            images = "".join(f"<td>{_image(pictures[task], f'{alt} {task}')}</td>" for task in sorted(pictures))
            rows.append(f"<tr><th>{html.escape(column.label)}</th>{images}</tr>")
        if rows:
            parts.append(
                f"<h3>{html.escape(env_name(env))}</h3><div class='scroll'><table>{''.join(rows)}</table></div>"
            )
    notes = [
        f"Seed {PICTURE_SEED}'s final evaluation: the first episodes of each task, green where the episode reached "
        "its goal (the star, with the radius that counts as reached) and red where it did not; a circle marks "
        "each start."
    ]
    manipulation = sorted({env_name(env) for env in table.envs if not is_maze(env)})
    if manipulation:
        notes.append(f"No pictures for {', '.join(manipulation)}: manipulation environments have no maze to draw on.")
    if missing:
        notes.append(
            f"No pictures for {', '.join(missing)}: no FINISHED seed-{PICTURE_SEED} run with pictures "
            "(a run recorded before runs drew them has none)."
        )
    if not parts and not missing and not manipulation:
        return '<p class="note">No maze environment in this table.</p>'
    return "\n".join(parts + [f'<p class="note">{html.escape(" ".join(notes))}</p>'])


def _image(png: bytes, alt: str) -> str:
    return (
        f'<img alt="{html.escape(alt)}" height="{DISPLAY_HEIGHT_PX}" '
        f'src="data:image/png;base64,{base64.b64encode(png).decode("ascii")}">'
    )
