"""Write a benchmark or training dataset from prepared cases (`bronchopt make-dataset`).

Layout (DESIGN §4; all lengths mm, poses `T_world_cam`):

    <root>/dataset.json            format "bronchopt-dataset/1", mode, split, seed, generator settings,
                                   cases (with counts per level, initial-pose errors, the segmentation
                                   the case was prepared from and whether it is a phantom), total
                                   counts; written LAST, so its presence means the dataset is complete
    <root>/<case>/calibration.json width, height, fx, fy, cx, cy, depth_scale (100.0)
    <root>/<case>/mesh.ply, centerline.json, sdf.npz, case.json   copies of the prepared case
    <root>/<case>/images/<frame>.png     RGB at the ground-truth pose (6-digit zero-padded frame id)
    <root>/<case>/depths/<frame>.png     z-depth at the ground-truth pose, uint16 = round(mm * 100)
    <root>/<case>/poses.txt              TUM, ground truth per frame id
    <root>/<case>/init_poses.txt         TUM, the initial pose per pair id (the same poses as pairs.csv,
                                         for tools such as evo)
    <root>/<case>/pairs.csv              pair_id,frame_id,level,pose_distance,branch_id,generation,
                                         tx,ty,tz,qx,qy,qz,qw   (the initial pose, TUM field order)
    train mode only:
    <root>/<case>/images_init/<pair>.png, depths_init/<pair>.png   RGB and depth at the initial pose

One pair per frame: `pair_id == frame_id`. A ground-truth pose whose camera centre has SDF > -0.5 mm
gets no frame id; a frame for which no usable initial pose is found within the sampling limits
(`SamplingConfig.max_tries` / `max_draws`) is dropped, leaving a gap in the ids (counted per case in
dataset.json as `frames_dropped`). Frame ids follow the centerline order (benchmark) or the draw order
(train).

Sampling (`sampling.py`): ground-truth poses every `step_mm` along each branch (benchmark) or uniform
along the centerlines (train, default count = total length / step_mm), drawn in the main process from
`SeedSequence([seed, case_index])`; all per-frame randomness (the perturbation, the sensor noise of
each image) comes from `SeedSequence([seed, case_index, frame_id])`, so the output does not depend on
the number of workers or the scheduling. With `balanced`, frame `k` of a case must reach level
`LEVELS[k % 3]` (rejection sampling), so the levels have equal counts (when no frame is dropped and the
frame count is a multiple of 3). Without it, D >= 1.6 is redrawn.

Determinism and resumption: the same inputs and seed give byte-identical files (nothing holds a time
or a machine). Every file is written to a temporary name and renamed (`fileio.atomic_path`). Each
finished frame leaves a record in `<root>/.partial/<case>/<frame>.json` (after its images); `resume`
skips frames with a record and their files, and the finished dataset is identical to an uninterrupted
run. `.partial/` (and its `settings.json`, against which a resumed run is checked) is deleted once
dataset.json is written. Every case is loaded (and a bad case file refused) before anything is written;
a run that fails or is interrupted before its first frame is finished removes what it wrote, so a plain
rerun is not refused.

Work is spread over a process pool ("forkserver" where available, else "spawn": a forked child of a
process that has used Embree deadlocks), one pool per case whose initializer loads the case and builds
one `Raycaster` and one `Shader` per worker; `workers=1` runs in this process. A script that calls
`make_dataset` with several workers needs the usual `if __name__ == "__main__":` guard, as with any
non-fork multiprocessing. Per frame: one full-size cast and shade at the ground truth, the cheap checks
of the initial pose (SDF at its centre, co-visibility by ~1000 rays, see `sampling.py`), and in train
mode one more full-size cast and shade at the initial pose; PNGs at zlib level 1 (`images.encode_png`).
Pool workers ignore SIGINT (`parallel.quiet_pool`): Ctrl-C ends the run with one line from the parent.
The case files are copies, not hard links: editing a dataset's mesh never changes the prepared case or
another dataset (the copy costs about as much as one rendered frame per case; BENCHMARKS.md).
"""

from __future__ import annotations

import argparse
import json
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal, Sequence

import numpy as np
import torch

from bronchopt import __version__, fileio
from bronchopt.anatomy.sdf import SDFGrid
from bronchopt.case import CASE_FILES, load_case
from bronchopt.dataset.sampling import (LEVELS, CenterlineSample, SamplingConfig, centerline_poses,
                                        grid_surface_points, pose_from_values, quantize_pose,
                                        sample_initial_pose, spread_evenly)
from bronchopt.errors import InputError
from bronchopt.parallel import pool_context, quiet_pool, raise_init_error
from bronchopt.geometry.camera import DEFAULT_CAMERA, Camera
from bronchopt.geometry.se3 import rotation_angle
from bronchopt.geometry.tum import write_tum
from bronchopt.images import DEPTH_SCALE, write_depth_png, write_rgb_png
from bronchopt.render.appearance import (AppearanceConfig, Shader, add_appearance_arguments, check_appearance,
                                          make_shader)
from bronchopt.render.raycast import Raycaster

FORMAT = "bronchopt-dataset/1"
PAIRS_HEADER = "pair_id,frame_id,level,pose_distance,branch_id,generation,tx,ty,tz,qx,qy,qz,qw"
PARTIAL = ".partial"


def frame_name(frame_id: int) -> str:
    """File stem of a frame or pair: the id zero-padded to 6 digits."""
    return f"{frame_id:06d}"


@dataclass(frozen=True)
class DatasetConfig:
    """Everything that determines a dataset's content (saved in dataset.json as `generator`).

    Attributes:
        mode: "benchmark" (evaluation pairs) or "train" (also writes the views at the initial poses).
        seed: seed of all sampling and noise.
        camera: intrinsics and size of every image.
        sampling: pose sampling and perturbation settings.
        appearance: shading settings; `texture_seed` is the appearance seed.
        pairs_per_case: cap on pairs per case, spread evenly over the centerlines (benchmark) or the
            number of training poses (train); None = every `step_mm` (benchmark) or total length /
            step_mm (train).
        balanced: target levels round-robin per frame, for equal counts per level.
        look: "default", "randomized" or FILE.py:NAME (`render.appearance.make_shader`).
        style: CycleGAN generator checkpoint translating every frame, or None.
    """

    mode: Literal["benchmark", "train"]
    seed: int
    camera: Camera
    sampling: SamplingConfig
    appearance: AppearanceConfig
    pairs_per_case: int | None = None
    balanced: bool = False
    look: str = "default"
    style: str | None = None

    def to_dict(self) -> dict:
        return {
            "mode": self.mode, "seed": self.seed, "camera": self.camera.to_dict(),
            "sampling": asdict(self.sampling), "appearance": asdict(self.appearance),
            "pairs_per_case": self.pairs_per_case, "balanced": self.balanced,
            "one_pair_per_frame": True,
            "covisibility": "ray test of a covis_grid^2 grid of ground-truth surface points",
            "bronchopt": __version__,
            **({"look": self.look} if self.look != "default" else {}),
            **({"style": self.style} if self.style is not None else {}),
        }


# --- per-frame work (runs in the workers) ----------------------------------------------------------

@dataclass(frozen=True)
class _Task:
    frame_id: int
    T_gt: np.ndarray  # (4, 4) float64, quantised
    branch_id: int
    generation: int
    target_level: str | None


@dataclass
class _WorkerState:
    config: DatasetConfig
    case_idx: int
    out_dir: Path
    raycaster: Raycaster
    shader: Shader
    sdf: SDFGrid

    @classmethod
    def load(cls, config: DatasetConfig, case_idx: int, case_dir: Path, out_dir: Path) -> "_WorkerState":
        case = load_case(case_dir)
        raycaster = Raycaster.from_mesh(case.mesh)
        shader = make_shader(raycaster, config.appearance, config.look, config.style)
        return cls(config, case_idx, out_dir, raycaster, shader, case.sdf)


_STATE: _WorkerState | None = None


def _init_worker(config: DatasetConfig, case_idx: int, case_dir: Path, out_dir: Path) -> None:
    global _STATE
    # One thread per worker: the pool is the parallelism, and a fixed thread count keeps torch's
    # shading bit-identical between runs with any number of workers.
    torch.set_num_threads(1)
    _STATE = _WorkerState.load(config, case_idx, case_dir, out_dir)


def _record_dir(out_dir: Path) -> Path:
    """The folder of a case's frame records during a run: `<out>/.partial/<case>/`, beside the case's `out_dir`."""
    return out_dir.parent / PARTIAL / out_dir.name


def _record_path(out_dir: Path, frame_id: int) -> Path:
    return _record_dir(out_dir) / f"{frame_name(frame_id)}.json"


def _frame_files(out_dir: Path, frame_id: int, mode: str) -> list[Path]:
    name = f"{frame_name(frame_id)}.png"
    files = [out_dir / "images" / name, out_dir / "depths" / name]
    if mode == "train":
        files += [out_dir / "images_init" / name, out_dir / "depths_init" / name]
    return files


def _noise_seed(ss: np.random.SeedSequence) -> int:
    return int(ss.generate_state(1)[0])


def _render_frame(task: _Task) -> dict:
    """Sample the initial pose of one frame, write its images and its record; return the record."""
    raise_init_error()
    st = _STATE
    cfg = st.config
    cam = cfg.camera
    ss_pose, ss_noise, ss_noise_init, ss_look = np.random.SeedSequence([cfg.seed, st.case_idx, task.frame_id]).spawn(4)
    hits = st.raycaster.cast(task.T_gt, cam)
    points = grid_surface_points(hits.depth[0].numpy(), task.T_gt, cam, cfg.sampling.covis_grid)
    init = sample_initial_pose(task.T_gt, points, st.raycaster, st.sdf, cam, cfg.sampling,
                               np.random.default_rng(ss_pose), target_level=task.target_level)
    record: dict = {"frame_id": task.frame_id, "branch_id": task.branch_id, "generation": task.generation}
    if init is None:
        record["dropped"] = True
    else:
        T_gt_t = torch.as_tensor(task.T_gt)
        files = _frame_files(st.out_dir, task.frame_id, cfg.mode)
        rgb = st.shader(hits, T_gt_t, cam, seed=_noise_seed(ss_noise), look_seed=_noise_seed(ss_look))
        write_rgb_png(files[0], rgb[0])
        write_depth_png(files[1], hits.depth[0])
        if cfg.mode == "train":
            T_init_t = torch.as_tensor(init.T_world_cam)
            hits_init = st.raycaster.cast(init.T_world_cam, cam)
            write_rgb_png(files[2], st.shader(hits_init, T_init_t, cam, seed=_noise_seed(ss_noise_init),
                                             look_seed=_noise_seed(ss_look))[0])
            write_depth_png(files[3], hits_init.depth[0])
        record.update(
            dropped=False, level=init.level, pose_distance=init.distance, init=list(init.fields),
            trans_err_mm=float(np.linalg.norm(init.T_world_cam[:3, 3] - task.T_gt[:3, 3])),
            rot_err_rad=float(rotation_angle(torch.as_tensor(task.T_gt), torch.as_tensor(init.T_world_cam))),
            covisible=init.covisible, tries=init.tries,
        )
    fileio.write_json(_record_path(st.out_dir, task.frame_id), record)
    return record


# --- the run (main process) ------------------------------------------------------------------------

@dataclass
class _CaseJob:
    index: int
    name: str
    src: Path
    out: Path
    samples: list[CenterlineSample] = field(default_factory=list)


def _check_options(mode: str, seed: int, camera: Camera, max_trans_mm, max_rot_rad, pairs_per_case, workers: int,
                   step_mm: float) -> SamplingConfig:
    if mode not in ("benchmark", "train"):
        raise InputError(f"The dataset mode must be 'benchmark' or 'train', got {mode!r}.")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"The seed must be a non-negative integer, got {seed!r}.")
    if camera.width < 8 or camera.height < 8:
        raise InputError(f"The image size must be at least 8 x 8 pixels, got {camera.width} x {camera.height}.")
    if pairs_per_case is not None and pairs_per_case < 1:
        raise InputError(f"--pairs must be at least 1, got {pairs_per_case}.")
    if workers < 1:
        raise InputError(f"--workers must be at least 1, got {workers}.")
    for name, value in (("--max-trans-mm", max_trans_mm), ("--max-rot-rad", max_rot_rad)):
        if value is not None and not (np.isfinite(value) and value >= 0):
            raise InputError(f"{name} must be a non-negative number, got {value}.")
    if not (np.isfinite(step_mm) and step_mm > 0):
        raise InputError(f"The pose spacing must be positive, got {step_mm} mm.")
    try:
        return SamplingConfig.for_mode(mode, max_trans_mm=max_trans_mm, max_rot_rad=max_rot_rad, step_mm=step_mm)
    except ValueError as e:
        raise InputError(f"Bad sampling setting: {e}.") from None


def _settings(config: DatasetConfig, jobs: list[_CaseJob]) -> dict:
    """What a resumed run must share with the interrupted one, in its JSON form (tuples as lists)."""
    return json.loads(json.dumps({"format": FORMAT, "generator": config.to_dict(),
                                  "cases": [{"name": j.name, "source": str(j.src)} for j in jobs]}))


def _prepare_output(out: Path, settings: dict, resume: bool) -> bool:
    """Check the output folder; returns True when it already holds this finished dataset."""
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: the output exists and is not a folder.")
    partial = out / PARTIAL / "settings.json"
    if out.is_dir() and any(out.iterdir()):
        if not resume:
            raise InputError(f"{out}: the output folder exists and is not empty; choose a new --out, or pass "
                             f"--resume to finish an interrupted run.")
        if partial.is_file():
            if fileio.read_json_dict(partial) != settings:
                raise InputError(f"{out}: the interrupted run there used other settings or cases; resume it "
                                 f"with the same options, or choose a new --out.")
        elif (out / "dataset.json").is_file():
            meta = fileio.read_json_dict(out / "dataset.json") or {}
            if {k: meta.get(k) for k in ("format", "generator")} != {k: settings[k] for k in ("format", "generator")}:
                raise InputError(f"{out}: holds a finished dataset made with other settings.")
            return True
        else:
            raise InputError(f"{out}: not an interrupted `bronchopt make-dataset` run (no {PARTIAL}/settings.json); "
                             f"choose a new --out.")
    fileio.ensure_writable_dir(out)
    if resume:
        _remove_temporaries(out)
    fileio.write_json(partial, settings)
    return False


def _remove_temporaries(out: Path) -> None:
    """Delete the temporary files (`.<name>.<random>.tmp<suffix>`) a killed run left behind."""
    for path in out.rglob(".*.tmp*"):
        if path.is_file():
            path.unlink()


def _copy(src: Path, dst: Path) -> None:
    with fileio.atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)


def _write_case_static(job: _CaseJob, camera: Camera) -> None:
    fileio.write_json(job.out / "calibration.json", {**camera.to_dict(), "depth_scale": DEPTH_SCALE})
    for name in CASE_FILES:
        _copy(job.src / name, job.out / name)


def anatomy_source(case_dir: Path) -> tuple[str | None, bool | None]:
    """The segmentation a prepared case came from (its case.json `source`) and whether that is a
    bronchopt phantom (its NIfTI description says so); None for what cannot be told (a moved source)."""
    try:
        info = json.loads((case_dir / "case.json").read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return None, None
    source = info.get("source") if isinstance(info, dict) else None
    if isinstance(info, dict) and isinstance(info.get("phantom"), bool):
        return source, info["phantom"]
    if not isinstance(source, str) or not Path(source).is_file():
        return source if isinstance(source, str) else None, None
    try:
        import nibabel as nib

        descrip = bytes(nib.load(source).header["descrip"]).rstrip(b"\0")
    except Exception:  # an unreadable source only means "unknown"
        return source, None
    return source, descrip.startswith(b"bronchopt phantom")


def _tasks(job: _CaseJob, config: DatasetConfig) -> list[_Task]:
    tasks = []
    for frame_id, s in enumerate(job.samples):
        T_gt, _ = quantize_pose(s.T_world_cam)
        target = LEVELS[frame_id % len(LEVELS)] if config.balanced else None
        tasks.append(_Task(frame_id, T_gt, s.branch_id, s.generation, target))
    return tasks


def _load_record(job: _CaseJob, task: _Task, mode: str) -> dict | None:
    path = _record_path(job.out, task.frame_id)
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
    except ValueError:
        return None
    if not record.get("dropped") and not all(p.is_file() for p in _frame_files(job.out, task.frame_id, mode)):
        return None
    return record


def _run_tasks(tasks: list[_Task], job: _CaseJob, config: DatasetConfig, workers: int, bar) -> list[dict]:
    global _STATE
    if not tasks:
        return []
    args = (config, job.index, job.src, job.out)
    if workers == 1 or len(tasks) == 1:
        threads = torch.get_num_threads()
        try:
            _init_worker(*args)
            out = []
            for t in tasks:
                out.append(_render_frame(t))
                bar.update(1)
            return out
        finally:
            _STATE = None
            torch.set_num_threads(threads)
    ctx = pool_context(preload=[__name__])
    out = []
    chunk = max(1, min(8, len(tasks) // (4 * workers)))
    try:
        with quiet_pool(ctx, min(workers, len(tasks)), _init_worker, args) as pool:
            for record in pool.imap(_render_frame, tasks, chunksize=chunk):
                out.append(record)
                bar.update(1)
    except BaseException:
        # The pool's workers are killed where they stand (and joined) on the way out, so one may leave
        # the temporary file it was writing, a frame's files or its record; none of them can write once
        # the pool is gone.
        for folder in (job.out, _record_dir(job.out)):
            _remove_temporaries(folder)
        raise
    return out


def _case_summary(job: _CaseJob, records: list[dict]) -> dict:
    kept = [r for r in records if not r["dropped"]]
    counts = {lv: sum(r["level"] == lv for r in kept) for lv in LEVELS}
    errors = {}
    for lv in LEVELS:
        rs = [r for r in kept if r["level"] == lv]
        if rs:
            errors[lv] = {
                "trans_mm_mean": round(float(np.mean([r["trans_err_mm"] for r in rs])), 4),
                "trans_mm_std": round(float(np.std([r["trans_err_mm"] for r in rs])), 4),
                "rot_rad_mean": round(float(np.mean([r["rot_err_rad"] for r in rs])), 4),
                "rot_rad_std": round(float(np.std([r["rot_err_rad"] for r in rs])), 4),
            }
    segmentation, phantom = anatomy_source(job.src)
    return {
        "name": job.name, "source": str(job.src), "segmentation": segmentation, "phantom": phantom,
        "frames_sampled": len(records),
        "frames_dropped": len(records) - len(kept), "pairs": len(kept), "counts": counts,
        "initial_error": errors,
        "covisible_mean": round(float(np.mean([r["covisible"] for r in kept])), 4) if kept else None,
    }


def _write_case_tables(job: _CaseJob, tasks: list[_Task], records: list[dict]) -> None:
    by_id = {t.frame_id: t for t in tasks}
    kept = [r for r in sorted(records, key=lambda r: r["frame_id"]) if not r["dropped"]]
    ids = [r["frame_id"] for r in kept]
    poses = np.stack([by_id[i].T_gt for i in ids]) if ids else np.zeros((0, 4, 4))
    write_tum(job.out / "poses.txt", [frame_name(i) for i in ids], poses,
              comment=f"bronchopt dataset case {job.name}: ground-truth T_world_cam per frame id (mm)")
    lines = [PAIRS_HEADER]
    for r in kept:
        lines.append(f"{r['frame_id']},{r['frame_id']},{r['level']},{r['pose_distance']:.9f},{r['branch_id']},"
                     f"{r['generation']},{','.join(r['init'])}")
    fileio.write_text(job.out / "pairs.csv", "\n".join(lines) + "\n")
    init = np.stack([pose_from_values([float(f) for f in r["init"]]) for r in kept]) if kept else np.zeros((0, 4, 4))
    write_tum(job.out / "init_poses.txt", [frame_name(r["frame_id"]) for r in kept], init,
              comment=f"bronchopt dataset case {job.name}: initial T_world_cam per pair id (mm), as in pairs.csv")


def make_dataset(
    case_dirs: Sequence[str | Path],
    out: str | Path,
    mode: Literal["benchmark", "train"] = "benchmark",
    seed: int = 0,
    camera: Camera = DEFAULT_CAMERA,
    max_trans_mm: float | None = None,
    max_rot_rad: float | None = None,
    appearance_seed: int = 0,
    pairs_per_case: int | None = None,
    balanced: bool = False,
    workers: int = 2,
    resume: bool = False,
    progress: bool = True,
    step_mm: float = 5.0,
    appearance: AppearanceConfig | None = None,
    look: str = "default",
    style: str | Path | None = None,
) -> dict:
    """Render a dataset from prepared cases into `out`; returns the dataset.json content.

    Args:
        case_dirs: prepared case folders (`bronchopt prepare`); their folder names name the cases.
        out: dataset root; must not exist or be empty, unless `resume`.
        mode: "benchmark" (±5 mm / ±25°, poses every `step_mm`) or "train" (±10 mm / ±0.44 rad, poses
            uniform along the centerlines; also writes images_init/ and depths_init/).
        seed: seed of all sampling and noise.
        camera: intrinsics and image size (e.g. `DEFAULT_CAMERA.resized(W, H)`).
        max_trans_mm, max_rot_rad: per-axis perturbation bounds overriding the mode's.
        appearance_seed: seed of the mucosa texture (`AppearanceConfig.texture_seed`).
        pairs_per_case: cap / count of pairs per case (see `DatasetConfig`).
        balanced: equal counts per level (round-robin target level per frame).
        workers: processes rendering frames (1 = in this process); the output does not depend on it.
        resume: finish an interrupted run in `out` (same options required).
        progress: show a tqdm progress bar on stderr.
        step_mm: ground-truth pose spacing along the centerlines (benchmark; train: default count).
        appearance: shading settings (default `AppearanceConfig()`); `appearance_seed` sets its texture seed.
        look: "default", "randomized" (a look per frame, shared by a frame's two views) or FILE.py:NAME.
        style: CycleGAN generator checkpoint translating every rendered frame (`--style`).
    Raises:
        InputError: bad options, a folder that is not a prepared case, two cases with the same name, an
            output that is not empty (without `resume`), not writable, or holds another run.
    """
    sampling = _check_options(mode, seed, camera, max_trans_mm, max_rot_rad, pairs_per_case, workers, step_mm)
    appearance = AppearanceConfig(**{**asdict(appearance or AppearanceConfig()), "texture_seed": int(appearance_seed)})
    config = DatasetConfig(mode=mode, seed=int(seed), camera=camera, sampling=sampling, appearance=appearance,
                           pairs_per_case=pairs_per_case, balanced=bool(balanced), look=look,
                           style=check_appearance(look, style))
    out = Path(out)
    if not case_dirs:
        raise InputError("Give at least one prepared case folder.")
    jobs: list[_CaseJob] = []
    for i, d in enumerate(case_dirs):
        src = Path(d).resolve()
        if not src.is_dir():
            raise InputError(f"{d}: no such case folder.")
        for name in CASE_FILES:
            if not (src / name).is_file():
                raise InputError(f"{d}: not a prepared case ({name} is missing); run `bronchopt prepare` first.")
        if src.name in {j.name for j in jobs}:
            raise InputError(f"{d}: two cases are named {src.name!r}; case folder names must be unique.")
        if src.name in (PARTIAL, "dataset.json"):
            raise InputError(f"{d}: a case folder may not be named {src.name!r}.")
        jobs.append(_CaseJob(i, src.name, src, out / src.name))
    # Every case is loaded (its files checked) before anything is written.
    for job in jobs:
        case = load_case(job.src)
        rng = np.random.default_rng(np.random.SeedSequence([config.seed, job.index]))
        samples = centerline_poses(case.tree, sampling, rng, n_train=pairs_per_case, sdf=case.sdf)
        job.samples = spread_evenly(samples, pairs_per_case) if mode == "benchmark" else samples
        if not job.samples:
            raise InputError(f"{job.src}: no camera pose fits in the lumen on its centerline.")
    settings = _settings(config, jobs)
    created = not out.exists()
    if _prepare_output(out, settings, resume):
        return json.loads((out / "dataset.json").read_text())
    try:
        return _render(out, jobs, config, workers, progress)
    except BaseException:
        if not resume and not any((out / PARTIAL).glob("*/*.json")):
            _remove_run(out, created)  # nothing to resume: leave the folder as it was
        raise


def _remove_run(out: Path, created: bool) -> None:
    """Delete what a run that finished no frame wrote (`out` was absent or empty before it)."""
    if created:
        shutil.rmtree(out, ignore_errors=True)
        return
    for child in out.iterdir():
        if child.is_dir() and not child.is_symlink():
            shutil.rmtree(child, ignore_errors=True)
        else:
            child.unlink(missing_ok=True)


def _render(out: Path, jobs: list[_CaseJob], config: DatasetConfig, workers: int, progress: bool) -> dict:
    from tqdm import tqdm

    mode, camera = config.mode, config.camera
    total = sum(len(j.samples) for j in jobs)
    summaries = []
    with tqdm(total=total, disable=not progress, unit="frame", desc="make-dataset") as bar:
        for job in jobs:
            bar.set_postfix_str(job.name)
            _write_case_static(job, camera)
            tasks = _tasks(job, config)
            done = {t.frame_id: r for t in tasks if (r := _load_record(job, t, mode)) is not None}
            bar.update(len(done))
            todo = [t for t in tasks if t.frame_id not in done]
            for r in _run_tasks(todo, job, config, workers, bar):
                done[r["frame_id"]] = r
            records = [done[t.frame_id] for t in tasks]
            _write_case_tables(job, tasks, records)
            summaries.append(_case_summary(job, records))

    counts = {lv: sum(s["counts"][lv] for s in summaries) for lv in LEVELS}
    counts["total"] = sum(counts[lv] for lv in LEVELS)
    meta = {
        "format": FORMAT, "mode": mode, "split": "test" if mode == "benchmark" else "train", "seed": config.seed,
        "generator": config.to_dict(), "cases": summaries, "counts": counts,
        "levels": {"measure": "D = theta_rad + 0.1 * |dt|_mm", "easy": [0.0, 0.4], "medium": [0.4, 0.8],
                   "hard": [0.8, 1.6]},
    }
    fileio.write_json(out / "dataset.json", meta)
    shutil.rmtree(out / PARTIAL, ignore_errors=True)
    return meta


# --- command line ----------------------------------------------------------------------------------

def add_make_dataset_parser(subparsers) -> argparse.ArgumentParser:
    """Register `bronchopt make-dataset` on an argparse subparsers object."""
    p = subparsers.add_parser("make-dataset", help="prepared cases -> benchmark or training dataset "
                              "(images, depths, poses, pairs)")
    p.add_argument("cases", type=Path, nargs="+", metavar="CASE_DIR", help="prepared case folder(s)")
    p.add_argument("--out", type=Path, required=True, help="dataset folder to write (new or empty)")
    p.add_argument("--mode", choices=("benchmark", "train"), default="benchmark",
                   help="benchmark: poses every 5 mm, ±5 mm / ±25°; train: uniform poses, ±10 mm / ±0.44 rad, "
                        "plus the views at the initial poses (default benchmark)")
    p.add_argument("--seed", type=int, default=0, help="seed of all sampling and noise (default 0)")
    p.add_argument("--size", type=int, nargs=2, metavar=("W", "H"), help="image size (default 200 200; the "
                   "default bronchoscope intrinsics are scaled)")
    p.add_argument("--max-trans-mm", type=float, help="per-axis translation perturbation bound, mm (default by mode)")
    p.add_argument("--max-rot-rad", type=float, help="per-axis rotation perturbation bound, rad (default by mode)")
    p.add_argument("--step-mm", type=float, default=5.0, help="pose spacing along the centerlines (default 5)")
    p.add_argument("--appearance-seed", type=int, default=0, help="seed of the mucosa texture (default 0)")
    p.add_argument("--pairs", type=int, help="at most N pairs per case, spread over the centerlines "
                   "(train: exactly N poses)")
    p.add_argument("--balanced", action="store_true", help="equal numbers of easy, medium and hard pairs")
    p.add_argument("--workers", type=int, default=2, help="rendering processes (default 2)")
    p.add_argument("--resume", action="store_true", help="finish an interrupted run in --out")
    add_appearance_arguments(p)
    p.set_defaults(func=run_make_dataset)
    return p


def run_make_dataset(args: argparse.Namespace) -> None:
    camera = DEFAULT_CAMERA if args.size is None else _resized(DEFAULT_CAMERA, *args.size)
    meta = make_dataset(args.cases, args.out, mode=args.mode, seed=args.seed, camera=camera,
                        max_trans_mm=args.max_trans_mm, max_rot_rad=args.max_rot_rad,
                        appearance_seed=args.appearance_seed, pairs_per_case=args.pairs, balanced=args.balanced,
                        workers=args.workers, resume=args.resume, step_mm=args.step_mm, look=args.appearance,
                        style=args.style)
    c = meta["counts"]
    dropped = sum(s["frames_dropped"] for s in meta["cases"])
    print(f"dataset {args.out}: {c['total']} pairs over {len(meta['cases'])} case(s) (easy {c['easy']}, "
          f"medium {c['medium']}, hard {c['hard']}; {dropped} frame(s) without a usable initial pose)")


def _resized(camera: Camera, width: int, height: int) -> Camera:
    if width < 8 or height < 8:
        raise InputError(f"--size must be at least 8 8, got {width} {height}.")
    return camera.resized(width, height)
