"""A stage run over many scenes: validate every input, take the output lock, plan the tasks,
run them, write the report.

The CLI parses options and calls `run_stage`; benchmarks and tests call the same function.
Bad input (a manifest, the output folder, the backend) raises InputError before anything is
written; a scene that fails is recorded in the report and the others go on.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, Callable

from .atomic import remove_temporaries
from .errors import InputError, ManifestError
from .lock import output_lock
from .manifest import Manifest, load_manifest
from .manifest_doc import manifest_warnings, name_problem
from .parallel import (
    SceneResult,
    Unit,
    check_backend,
    join_chunks,
    run_units,
    summary_line,
    write_report,
)


@dataclass(frozen=True)
class RunOptions:
    """How a stage runs; none of it changes what a scene's cache holds."""

    jobs: int | None = None  # scenes in parallel (None: every core)
    backend: str = "loky"  # loky | dask | ray
    scheduler: str | None = None  # dask tcp://HOST:PORT or ray address (None: local)
    timeout: float | None = None  # seconds a scene may take
    overwrite: bool = False  # redo scenes whose cache is current
    strict_paths: bool = False  # refuse manifests whose paths leave their image_root
    progress: bool | None = None  # None: a bar on a terminal only


@dataclass
class RunOutcome:
    stage: str
    results: list[SceneResult]
    seconds: float
    report: Path
    # scene -> what makes it give nothing
    warnings: dict[str, list[str]] = field(default_factory=dict)

    @property
    def failed(self) -> list[SceneResult]:
        return [r for r in self.results if r.status == "failed"]

    def summary(self) -> str:
        """One line: counts, time, the report's path and the failed scenes' names."""
        line = summary_line(self.stage, self.results, self.seconds, self.report)
        n = sum(len(w) for w in self.warnings.values())
        return line + (f"; {n} warning{'s' * (n > 1)} (in the report)" if n else "")


@dataclass(frozen=True)
class Stage:
    """A per-scene stage: `task(manifest, out_dir=, cfg=, **extra)` (and `overwrite=` when it
    keeps a cache); `merge` joins a scene's chunks; `check(manifest)` refuses a scene the stage
    cannot use (InputError)."""

    name: str
    task: Callable[..., tuple[str, Path, dict]]
    cached: bool = True
    merge: Callable[..., tuple[str, Path, dict]] | None = None
    check: Callable[[Manifest], None] | None = None
    # refuses a config the scene cannot use (InputError), beyond the configs' own check_manifest
    check_config: Callable[[Manifest, Any], None] | None = None
    preload: tuple[str, ...] = ()  # modules its scenes' processes import (beyond parallel.PRELOAD)


def check_configs(m: Manifest, cfg: Any, extra: dict) -> None:
    """What the configs can check against a scene (e.g. a camera name) before it runs: each
    config's check_manifest; InputError naming the manifest and the field."""
    for where, c in [("", cfg), *((f"{k}.", v) for k, v in extra.items())]:
        if hasattr(c, "check_manifest"):
            try:
                c.check_manifest(m, where)
            except ValueError as exc:
                field, _, why = str(exc).partition(": ")
                raise InputError(m.file, field, why) from None


def load_manifests(
    paths: list[Path], *, strict_paths: bool = False, check_images: bool = True
) -> list[Manifest]:
    """Every manifest, validated before any work starts; two manifests of one scene name are a
    ManifestError (their caches would overwrite each other)."""
    loaded = [load_manifest(p, check_images=check_images, strict_paths=strict_paths) for p in paths]
    seen: dict[str, str] = {}
    for m in loaded:
        if m.scene in seen:
            raise ManifestError(
                m.file, "scene", f"scene name '{m.scene}' also used by {seen[m.scene]}"
            )
        seen[m.scene] = m.file
    return loaded


def prepare_out(out: Path, option: str = "--out") -> Path:
    """Create the output folder and prove it writable (a probe file, which also catches a
    read-only file system for root); InputError naming the option otherwise."""
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-probe.", dir=out)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise InputError(option, str(out), f"cannot write there ({exc.strerror or exc})") from None
    return out


def check_writable(path: Path, option: str) -> None:
    """InputError naming the option unless `path` (a folder, or a file's folder) could be written:
    the nearest folder that exists takes a probe file. Nothing is left behind or created."""
    probe_dir = Path(path).absolute()
    while not probe_dir.exists():
        probe_dir = probe_dir.parent
    if not probe_dir.is_dir():
        raise InputError(option, str(path), f"cannot write there ({probe_dir} is not a folder)")
    try:
        fd, probe = tempfile.mkstemp(prefix=".write-probe.", dir=probe_dir)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise InputError(option, str(path), f"cannot write there ({exc.strerror or exc})") from None


def check_scene_folders(out: Path, loaded: list[Manifest]) -> None:
    """InputError when OUT/<scene> of some scene is in the way: a file, not a folder."""
    for m in loaded:
        folder = Path(out) / m.scene
        if folder.exists() and not folder.is_dir():
            raise InputError(
                folder, "", f"is in the way of scene {m.scene}'s output folder (not a folder)"
            )


def plan_units(
    paths: list[Path], loaded: list[Manifest], task: Callable, chunk_frames: int | None
) -> list[Unit]:
    """One unit per scene, or one per chunk of `chunk_frames` frames for the longer scenes."""
    units = []
    for path, m in zip(paths, loaded):
        if not chunk_frames or len(m.frames) <= chunk_frames:
            units.append(Unit(Path(path), task))
        else:
            n = -(-len(m.frames) // chunk_frames)
            units += [Unit(Path(path), partial(task, chunk=(k, chunk_frames)), k) for k in range(n)]
    return units


def run_stage(
    name: str,
    manifests: list[Path],
    out: Path,
    cfg: Any,
    opts: RunOptions = RunOptions(),
    *,
    chunk_frames: int | None = None,
    **extra,
) -> RunOutcome:
    """Run the stage `name` (a verb: extract-matches, calibrate, triangulate, evaluate-pseudo)
    over the scenes under the output lock and write OUT/<stage>_report.json.

    cfg: the stage's config; extra: further configs of its task (triangulate: calibration=).
    chunk_frames: split longer scenes into tasks of that many frames (stages with a merge).
    InputError before anything is written when an input is bad; scene failures are in the
    outcome (the CLI exits 1 on them).
    """
    stage = stages()[name]
    if chunk_frames and stage.merge is None:
        raise InputError("chunk_frames", str(chunk_frames), f"{name} does not split scenes")
    manifests = [Path(p) for p in manifests]
    loaded = load_manifests(manifests, strict_paths=opts.strict_paths)
    for m in loaded:
        if stage.check is not None:
            stage.check(m)
        check_configs(m, cfg, extra)
        if stage.check_config is not None:
            stage.check_config(m, cfg)
    check_backend(opts.backend, opts.scheduler)
    check_scene_folders(out, loaded)
    report_path = Path(out) / f"{name.replace('-', '_')}_report.json"
    if report_path.exists() and not _is_report(report_path, name):
        raise InputError(
            report_path,
            "",
            "exists and is not a report of this stage: move it away (it is not replaced)",
        )
    out = prepare_out(out)
    if stage.cached:
        extra["overwrite"] = opts.overwrite
    task = partial(stage.task, out_dir=out, cfg=cfg, **extra)
    t0 = time.perf_counter()
    with output_lock(out, name):
        _remove_stale_temporaries(out)  # from a killed run: the lock is ours
        units = plan_units(manifests, loaded, task, chunk_frames)
        results = run_units(
            units,
            jobs=opts.jobs,
            desc=name,
            backend=opts.backend,
            scheduler=opts.scheduler,
            timeout=opts.timeout,
            progress=opts.progress,
            preload=stage.preload,
        )
        if chunk_frames:
            results = join_chunks(
                results, partial(stage.merge, out_dir=out, cfg=cfg, chunk_frames=chunk_frames)
            )
    seconds = time.perf_counter() - t0
    config = {
        **cfg.to_dict(),
        **{k: v.to_dict() for k, v in extra.items() if hasattr(v, "to_dict")},
    }
    warnings = {m.scene: w for m in loaded if (w := manifest_warnings(m))}
    report = write_report(
        report_path, stage=name, config=config, results=results, seconds=seconds, warnings=warnings
    )
    return RunOutcome(name, results, seconds, report, warnings)


def run_rig_calibration(
    manifests: list[Path], out: Path, cfg: Any, name: str, opts: RunOptions = RunOptions()
) -> tuple[str, Path, dict]:
    """`calibrate --rig NAME`: one fit over the scenes of one rig -> OUT/NAME.calibration.json,
    under the output lock. InputError before anything is written when a manifest is bad, the
    scenes are not one rig or NAME is not a plain name."""
    from .calibration.rig import calibrate_rig, check_one_rig

    problem = name_problem(name, "rig name")
    if problem:
        raise InputError("--rig", name, problem)
    loaded = load_manifests([Path(p) for p in manifests], strict_paths=opts.strict_paths)
    for m in loaded:
        check_configs(m, cfg, {})
    check_one_rig(loaded)
    out = prepare_out(out)
    with output_lock(out, "calibrate"):
        return calibrate_rig(manifests, out, cfg, name=name, overwrite=opts.overwrite)


def _is_report(path: Path, stage: str) -> bool:
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and doc.get("stage") == stage and "scenes" in doc


def _remove_stale_temporaries(out: Path) -> None:
    """This tool's temporaries (atomic.TMP_NAME) in the scene folders and their chunk folders;
    other hidden files stay."""
    remove_temporaries(*[p for p in [*out.glob("*/"), *out.glob("*/*.chunks/")] if p.is_dir()])


def stages() -> dict[str, Stage]:
    """The per-scene stages by verb (imported here, lazily: the stages pull in OpenCV and torch)."""
    from .calibrate import calibrate
    from .chunks import merge_chunks
    from .evaluate_pseudo import evaluate_pseudo
    from .extract_matches import extract_matches
    from .gt import require_ground_truth
    from .triangulate import check_rig_calibration, triangulate

    return {
        "extract-matches": Stage(
            "extract-matches", extract_matches, merge=merge_chunks, preload=("torch",)
        ),
        "calibrate": Stage("calibrate", calibrate, preload=("scipy.optimize",)),
        "triangulate": Stage(
            "triangulate",
            triangulate,
            preload=("scipy.optimize",),
            check_config=check_rig_calibration,
        ),
        # a scene without GT would give an empty table and exit 0
        "evaluate-pseudo": Stage(
            "evaluate-pseudo", evaluate_pseudo, cached=False, check=require_ground_truth
        ),
    }
