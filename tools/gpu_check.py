"""One prepared GPU run: the CUDA path checked, throughput against the chip, the experiment at GPU scale.

Usage, from the repository root (no install; nothing can be fetched on the GPU machine)::

    PYTHONPATH=. python tools/gpu_check.py --out $OUT               # the GPU machine, < 9 min
    PYTHONPATH=. python tools/gpu_check.py --cpu-smoke --out /tmp/s  # every stage at toy size, CPU
    PYTHONPATH=. python tools/gpu_check.py --out $OUT --stages env,bf16_paper   # a rerun of some

Writes OUT/gpu_check.json (the figures; rewritten as soon as each stage ends, so a kill keeps what
was done), OUT/gpu_check.log (every command and its output), OUT/stages/<stage>.json (each stage's
figures, written while it runs) and OUT/experiment/ (the experiment's tables and eval.json files).
Bulky work files (worlds, shards, checkpoints) go to --work (default: a folder under the system
temporary directory), not to OUT. docs/benchmarks.md ("GPU") says what every JSON field means.

Every stage runs in its own process group under a timeout: its cap, cut to what the global budget
(--budget-s) leaves once the experiment's reserve is set aside, so a hung stage (an NCCL
rendezvous, a compilation) is killed and the others still run. A stage ends "pass", "fail" (with
`error`: what failed), "timeout" (its figures so far are kept) or "skipped" (with `reason`).
open3d and isal are optional: synth casts rays with the numba BVH without open3d
(mf360/synthetic/bvh.py), the evaluation runs with --no-chamfer, PNGs inflate with zlib.

Stages, in order (the world for the experiment is synthesised in the background from the end of
`data` on, on the machine's cores, while the GPU stages run):
  env         the card, its dense bf16 peak (by name), the software, which optional modules import
  data        a small synthetic world converted at 64 x 1024: the shards the checks train on
  bf16_paper  one bf16-autocast AdamW train step and one eval step of `paper`, time and peak memory
  parity      the tiny preset's first 10 fp32 losses on CPU and on the device, same masks and data
  throughput  tiny / small / paper at 64 x 1024: the largest batch that fits (doubling), samples/s,
              model FLOP/s (FlopCounterMode) as a fraction of the card's bf16 dense peak (MFU)
  ddp_resume  torchrun --nproc-per-node 1: an NCCL (gloo on CPU) process group and DDP step; 20
              steps killed at step 10 and resumed by `mf360 train --resume`, against an
              uninterrupted run (and, if they differ, a second one, which tells kernel
              nondeterminism apart)
  cuda_cli    `mf360 train`, `mf360 evaluate` and `mf360 finetune` with --device cuda
  compile     `mf360 train --compile` against eager: compile time, step time, losses
  loader      the training loop on real 64 x 1024 shards against the bare step on tensors in
              memory, per preset: does the loader keep up
  experiment  the demo's protocol at GPU scale: fusion and LiDAR-only models of a preset larger
              than tiny, several training seeds, `mf360 evaluate` with every control and
              baseline, the demo's table per seed and mean ± std over training seeds
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import csv
import dataclasses
import datetime as dt
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

TOOLS = Path(__file__).resolve().parent
REPO = TOOLS.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(TOOLS))

STAGES = (
    "env",
    "data",
    "bf16_paper",
    "parity",
    "throughput",
    "ddp_resume",
    "cuda_cli",
    "compile",
    "loader",
    "experiment",
)
# `world` runs in the background (started after `data`); `loader` and `experiment` wait for it.
BACKGROUND = "world"
STATUSES = ("pass", "fail", "timeout", "skipped")
# The parity check's tolerance: |loss_device - loss_cpu| / loss_cpu at each of the 10 steps,
# fp32 with TF32 off on both sides, the same initial weights, batches and masks.
PARITY_RTOL = 1e-3


@dataclass(frozen=True)
class Plan:
    """Every size of one run (`GPU` on the GPU machine, `SMOKE` on a CPU)."""

    device: str
    budget_s: float
    experiment_reserve_s: float  # kept free for the experiment by the stages before it
    caps_s: dict[str, float]
    # the small world the checks train on
    check_world: tuple[int, int, int]  # sequences, frames, image size
    check_width: int
    bf16_preset: str
    bf16_batch: int
    bf16_size: tuple[int, int] | None  # None: the preset's 64 x 1024
    timed_repeats: int
    parity_steps: int
    ddp_steps: int  # killed at half, checkpoints every quarter
    # Extra environment of every process (the smoke run: one torch thread on a shared CPU).
    env: dict[str, str]
    parity_batch: int
    ddp_batch: int
    ddp_workers: int
    cli_steps: int
    compile_preset: str
    compile_batch: int
    compile_steps: int
    # Extra environment of the compiled run: on a CPU smoke run, dynamo traces and AOT autograd
    # runs but inductor's code generation (minutes on 2 cores) is swapped for aot_eager.
    compile_env: dict[str, str]
    throughput_presets: tuple[str, ...]
    throughput_size: tuple[int, int]  # (H, W) of the synthetic tensors
    batch_start: int
    batch_max: int
    search_cap_s: float  # per preset, for the batch search
    loader_workers: int
    loader_batch: int
    loader_steps: int
    # the experiment's world and run
    world: tuple[int, int, int]
    world_test_sequences: int
    width: int
    loader_width: int  # the world converted again at this width for the loader check (0: no)
    preset: str
    batch_size: int
    lr: float
    warmup_steps: int
    train_workers: int
    seeds: tuple[int, ...]
    mask_seeds: str
    pilot_steps: int
    min_steps: int
    max_steps: int
    eval_reserve_s: float  # the evaluations' share of the experiment's time


GPU = Plan(
    device="cuda",
    budget_s=525.0,
    experiment_reserve_s=250.0,
    caps_s={
        "env": 60,
        "data": 150,
        "world": 330,
        "bf16_paper": 90,
        "parity": 60,
        "ddp_resume": 150,
        "cuda_cli": 100,
        "compile": 120,
        "throughput": 100,
        "loader": 60,
    },
    check_world=(2, 24, 400),
    check_width=1024,
    bf16_preset="paper",
    bf16_batch=8,
    bf16_size=None,
    timed_repeats=3,
    parity_steps=10,
    ddp_steps=20,
    env={},
    parity_batch=4,
    ddp_batch=4,
    ddp_workers=1,
    cli_steps=6,
    compile_preset="small",
    compile_batch=8,
    compile_steps=8,
    compile_env={},
    throughput_presets=("tiny", "small", "paper"),
    throughput_size=(64, 1024),
    batch_start=8,
    batch_max=256,
    search_cap_s=15.0,
    loader_workers=8,
    loader_batch=32,
    loader_steps=30,
    world=(32, 30, 400),
    world_test_sequences=2,
    width=256,
    loader_width=1024,
    preset="small",
    batch_size=32,
    lr=1e-3,
    warmup_steps=100,
    train_workers=6,
    seeds=(0, 1),
    mask_seeds="0,1,2",
    pilot_steps=30,
    min_steps=200,
    max_steps=20000,
    eval_reserve_s=60.0,
)

SMOKE = Plan(
    device="cpu",
    budget_s=175.0,
    experiment_reserve_s=55.0,
    caps_s={
        "env": 40,
        "data": 60,
        "world": 90,
        "bf16_paper": 40,
        "parity": 40,
        "ddp_resume": 90,
        "cuda_cli": 60,
        "compile": 60,
        "throughput": 40,
        "loader": 40,
    },
    check_world=(2, 8, 300),
    check_width=256,
    bf16_preset="tiny",
    bf16_batch=1,
    bf16_size=(64, 256),
    timed_repeats=1,
    parity_steps=3,
    ddp_steps=8,
    env={"OMP_NUM_THREADS": "1"},
    parity_batch=2,
    ddp_batch=2,
    ddp_workers=0,
    cli_steps=2,
    compile_preset="tiny",
    compile_batch=1,
    compile_steps=3,
    compile_env={"TORCH_COMPILE_OVERRIDE_BACKENDS": ">=0:aot_eager"},
    throughput_presets=("tiny", "small"),
    throughput_size=(64, 256),
    batch_start=1,
    batch_max=4,
    search_cap_s=6.0,
    loader_workers=0,
    loader_batch=2,
    loader_steps=4,
    world=(3, 6, 300),
    world_test_sequences=1,
    width=256,
    loader_width=0,
    preset="tiny",
    batch_size=2,
    lr=2e-3,
    warmup_steps=2,
    train_workers=0,
    seeds=(0, 1),
    mask_seeds="0",
    pilot_steps=2,
    min_steps=3,
    max_steps=3,
    eval_reserve_s=15.0,
)


# -- small helpers ------------------------------------------------------------------------------


class StageError(RuntimeError):
    """A check failed; the message names what."""


def now_iso() -> str:
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")


def write_json(path: Path, data: Any) -> None:
    """Atomically (a kill never leaves half a file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=_jsonable, allow_nan=False) + "\n")
    os.replace(tmp, path)


def _jsonable(value: Any) -> Any:
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "item"):
        return value.item()
    raise TypeError(f"not JSON-able: {type(value).__name__}")


def _finite(value: Any) -> Any:
    """NaN / inf as None, recursively (JSON has no NaN)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


def median(values: list[float]) -> float:
    s = sorted(values)
    n = len(s)
    return s[n // 2] if n % 2 else 0.5 * (s[n // 2 - 1] + s[n // 2])


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def child_env() -> dict[str, str]:
    """The environment of every process started: the repository first on the path."""
    env = dict(os.environ)
    parts = [str(REPO)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    env["PYTHONPATH"] = os.pathsep.join(dict.fromkeys(parts))
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def run_process(
    cmd: list[str], timeout_s: float, what: str, env: dict[str, str] | None = None
) -> str:
    """Run `cmd` in its own process group, echo its output to stdout (the log), return it.

    Raises:
        StageError: it exited non-zero (with its last output line) or ran past `timeout_s`
            (its whole process group is killed).
    """
    print(f"$ {' '.join(cmd)}", flush=True)
    if timeout_s <= 1:
        raise StageError(f"{what}: no time left in the budget")
    proc = subprocess.Popen(
        cmd,
        cwd=REPO,
        env={**child_env(), **(env or {})},
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    try:
        output, _ = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        kill_group(proc)
        output, _ = proc.communicate()
        sys.stdout.write(output or "")
        raise StageError(f"{what}: still running after {timeout_s:.0f} s, killed") from None
    sys.stdout.write(output)
    sys.stdout.flush()
    if proc.returncode != 0:
        lines = [line for line in output.splitlines() if line.strip()]
        last = lines[-1] if lines else "(no output)"
        raise StageError(f"{what}: exit status {proc.returncode}: {last}")
    return output


def _descendants(pid: int) -> list[int]:
    """Every process below `pid` (from /proc), whatever session it started."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError, IndexError, ValueError):
            parent = int(stat.read_text().rsplit(")", 1)[1].split()[1])
            children.setdefault(parent, []).append(int(stat.parent.name))
    out, todo = [], [pid]
    while todo:
        kids = children.get(todo.pop(), [])
        out += kids
        todo += kids
    return out


def kill_group(proc: subprocess.Popen) -> None:
    """SIGKILL `proc`'s process group and every descendant: torchrun starts its workers in
    sessions of their own, which a group kill alone leaves running (and holding RUN_DIR's lock)."""
    below = _descendants(proc.pid)
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)
    for pid in below:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, signal.SIGKILL)
    proc.wait()


# -- the child side: one stage in its own process -------------------------------------------------


class Stage:
    """What a stage function gets: its plan, folders, deadline, and `put` for its figures."""

    def __init__(self, name: str, plan: Plan, out: Path, work: Path, deadline: float) -> None:
        self.name = name
        self.plan = plan
        self.out = out
        self.work = work
        self.deadline = deadline  # time.time() by which the stage must end
        self.figures: dict[str, Any] = {}
        self.path = out / "stages" / f"{name}.json"
        self.started = time.time()

    def put(self, key: str, value: Any) -> None:
        """Record a figure and write the stage file at once (a timeout keeps it)."""
        self.figures[key] = _finite(value)
        self.flush()

    def flush(self) -> None:
        write_json(self.path, self.figures)

    def left_s(self) -> float:
        return self.deadline - time.time()

    def mf360(
        self,
        args: list[str],
        what: str | None = None,
        limit_s: float | None = None,
        env: dict[str, str] | None = None,
    ) -> str:
        """Run `python -m mf360 ARGS` within the stage's time (and `limit_s`)."""
        left = self.left_s() - 2.0
        return run_process(
            [sys.executable, "-m", "mf360", *args],
            left if limit_s is None else min(left, limit_s),
            what or f"mf360 {args[0]}",
            env,
        )

    @property
    def device(self) -> str:
        return self.plan.device

    def check_shards(self) -> Path:
        path = self.work / "check_shards"
        if not (path / "manifest.json").is_file():
            raise StageError(f"{path}: no shards (the data stage did not finish)")
        return path


def _synchronize(device: str) -> None:
    import torch

    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _peak_gib(device: str) -> float | None:
    import torch

    if not device.startswith("cuda"):
        return None
    return torch.cuda.max_memory_allocated() / 2**30


def _reset_peak(device: str) -> None:
    import torch

    if device.startswith("cuda"):
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats()


def _random_inputs(cfg: Any, batch: int, device: str, seed: int = 0) -> tuple:
    """Random normalised inputs of `cfg`'s sizes with 10 % empty pixels (as tools/bench_model.py)."""
    import torch

    g = torch.Generator().manual_seed(seed)
    lidar = torch.randn(batch, cfg.lidar_channels, *cfg.lidar_size, generator=g).to(device)
    valid = (torch.rand(batch, 1, *cfg.lidar_size, generator=g) > 0.1).to(device)
    camera = None
    if cfg.fusion != "none":
        camera = torch.randn(batch, cfg.camera_channels, *cfg.camera_size, generator=g).to(device)
    return lidar, valid, camera


def _train_config(**kw: Any) -> Any:
    from mf360.train import TrainConfig

    kw.setdefault("shards_dir", "")
    kw.setdefault("out_dir", "")
    return TrainConfig(**kw)


def _step_fn(model: Any, inputs: tuple, device: str, bf16: bool) -> Any:
    """One training step as `mf360 train` takes it: autocast forward, backward, clip, AdamW."""
    import torch

    from mf360.train.assemble import make_optimizer

    cfg = _train_config()
    optimizer, scheduler = make_optimizer(model, cfg, 1000)
    device_type = "cuda" if device.startswith("cuda") else "cpu"
    gen = torch.Generator(device=device)

    def step(seed: int = 0) -> float:
        gen.manual_seed(seed)
        with torch.autocast(device_type, dtype=torch.bfloat16, enabled=bf16):
            out = model(*inputs, generator=gen)
        optimizer.zero_grad(set_to_none=True)
        out.loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        optimizer.step()
        scheduler.step()
        return out.loss.detach()

    return step


def _timed(fn: Any, device: str, repeats: int) -> list[float]:
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        fn(i)
        _synchronize(device)
        times.append(time.perf_counter() - t0)
    return times


# -- stages ---------------------------------------------------------------------------------------


def stage_env(st: Stage) -> None:
    import importlib
    import platform

    import numpy
    import torch

    st.put("torch", torch.__version__)
    st.put("python", platform.python_version())
    st.put("numpy", numpy.__version__)
    st.put("cpu_count", os.cpu_count())
    st.put("machine", platform.platform())
    optional = {}
    for name in ("open3d", "isal", "numba", "pyarrow", "cv2", "torchmetrics", "xxhash"):
        try:
            module = importlib.import_module(name)
            optional[name] = getattr(module, "__version__", "present")
        except Exception:  # ImportError, or a library that fails to load
            optional[name] = None
    st.put("modules", optional)
    with contextlib.suppress(Exception):  # the GPU machine's copy may not be a git checkout
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, timeout=10
        ).stdout.strip()
        st.put("git_commit", commit or None)
    st.put("cuda_available", torch.cuda.is_available())
    if not st.device.startswith("cuda"):
        st.put("device_name", "cpu")
        return
    if not torch.cuda.is_available():
        raise StageError("torch.cuda.is_available() is False: no CUDA device to check")
    from bench_model import gpu_peak_tflops

    props = torch.cuda.get_device_properties(0)
    st.put("device_name", props.name)
    st.put("device_count", torch.cuda.device_count())
    st.put("memory_gib", props.total_memory / 2**30)
    st.put("capability", f"{props.major}.{props.minor}")
    st.put("cuda", torch.version.cuda)
    st.put("cudnn", torch.backends.cudnn.version())
    with contextlib.suppress(Exception):
        st.put("nccl", ".".join(map(str, torch.cuda.nccl.version())))
    st.put("bf16_supported", torch.cuda.is_bf16_supported())
    st.put("peak_bf16_tflops", gpu_peak_tflops("cuda:0", "bf16"))


def _synth_convert(
    st: Stage,
    world: tuple[int, int, int],
    root: Path,
    shards: dict[int, Path],
    test_sequences: int,
    val_fraction: float,
    spare_cores: int = 0,
) -> None:
    """`mf360 synth` + `mf360 convert` (panorama camera mode, index stored) on the machine's
    cores but `spare_cores` (left to the GPU stages running meanwhile)."""
    sequences, frames, image = world
    cores = str(max(1, (os.cpu_count() or 1) - spare_cores))
    st.put("workers", int(cores))
    t0 = time.perf_counter()
    if not (root / "synthetic.json").is_file():
        st.mf360(["synth", "--out", str(root), "--num-sequences", str(sequences), "--frames", str(frames), "--image-size", str(image), "--seed", "0", "--test-sequences", str(test_sequences), "--workers", cores, "--overwrite", "--quiet"])  # fmt: skip
    st.put("synth_s", time.perf_counter() - t0)
    st.put("frames", sequences * frames)
    for width, path in shards.items():
        t0 = time.perf_counter()
        if not (path / "manifest.json").is_file():
            st.mf360(["convert", str(root), "--out", str(path), "--width", str(width), "--camera-mode", "panorama", "--workers", cores, "--val-fraction", str(val_fraction), "--store-index", "--quiet"])  # fmt: skip
        manifest = json.loads((path / "manifest.json").read_text())
        st.put(f"convert_{width}_s", time.perf_counter() - t0)
        st.put(f"splits_{width}", {k: v.get("frames") for k, v in manifest["splits"].items()})


def stage_data(st: Stage) -> None:
    p = st.plan
    _synth_convert(
        st,
        p.check_world,
        st.work / "check_world",
        {p.check_width: st.work / "check_shards"},
        1,
        0.25,
    )


def stage_world(st: Stage) -> None:
    p = st.plan
    shards = {p.width: st.work / f"shards_{p.width}"}
    if p.loader_width and p.loader_width != p.width:
        shards[p.loader_width] = st.work / f"shards_{p.loader_width}"
    spare = 2 if (os.cpu_count() or 1) > 4 else 0
    _synth_convert(st, p.world, st.work / "world", shards, p.world_test_sequences, 0.15, spare)


def stage_bf16_paper(st: Stage) -> None:
    import torch

    from mf360.model import build_model, count_parameters, get_config

    p, dev = st.plan, st.device
    torch.manual_seed(0)
    sizes = {} if p.bf16_size is None else {"lidar_size": p.bf16_size, "camera_size": p.bf16_size}
    cfg = get_config(p.bf16_preset, **sizes)
    st.put("preset", p.bf16_preset)
    st.put("parameters", count_parameters(cfg))
    st.put("batch", p.bf16_batch)
    st.put("input", list(cfg.lidar_size))
    model = build_model(cfg).to(dev).train()
    inputs = _random_inputs(cfg, p.bf16_batch, dev)
    before = {k: v.detach().clone() for k, v in list(model.state_dict().items())[:4]}
    _reset_peak(dev)
    step = _step_fn(model, inputs, dev, bf16=True)
    losses = [float(step(0))]
    times = _timed(step, dev, p.timed_repeats)
    st.put("train_step_s", median(times))
    st.put("train_peak_memory_gib", _peak_gib(dev))
    losses.append(float(step(9)))
    st.put("train_losses", losses)
    if not all(math.isfinite(x) for x in losses):
        raise StageError(f"bf16 train step: loss not finite ({losses})")
    moved = any(not torch.equal(before[k], model.state_dict()[k]) for k in before)
    if not moved:
        raise StageError("bf16 train step: the AdamW step left the weights unchanged")
    grads = [q.grad for q in model.parameters() if q.grad is not None]
    if not grads or not all(torch.isfinite(g).all() for g in grads):
        raise StageError("bf16 train step: gradients missing or not finite")

    model.zero_grad(set_to_none=True)
    model.eval()
    _reset_peak(dev)
    device_type = "cuda" if dev.startswith("cuda") else "cpu"
    gen = torch.Generator(device=dev)

    def evaluate(i: int) -> Any:
        gen.manual_seed(i)
        with torch.no_grad(), torch.autocast(device_type, dtype=torch.bfloat16):
            return model(*inputs, generator=gen)

    out = evaluate(0)
    if out.pred.dtype != torch.bfloat16 and dev.startswith("cuda"):
        st.put("note", f"eval prediction dtype {out.pred.dtype} (autocast leaves it)")
    st.put("eval_loss", float(out.loss))
    st.put("eval_step_s", median(_timed(evaluate, dev, p.timed_repeats)))
    st.put("eval_peak_memory_gib", _peak_gib(dev))
    if not math.isfinite(float(out.loss)):
        raise StageError("bf16 eval step: loss not finite")


def stage_parity(st: Stage) -> None:
    import torch

    import mf360
    from mf360.model import build_model, get_config
    from mf360.shards.normalize import normalize_camera, normalize_lidar
    from mf360.train.assemble import make_optimizer

    p, dev = st.plan, st.device
    if dev.startswith("cuda"):
        # fp32 on both sides: no TF32 in matrix products or convolutions.
        torch.backends.cuda.matmul.allow_tf32 = False
        torch.backends.cudnn.allow_tf32 = False
    shards = st.check_shards()
    view = mf360.open_dataset(shards, "train")
    stats = view.stats
    ds = view.iterable(p.parity_batch, shuffle=False, drop_last=True, num_workers=0)
    batches = []
    n = p.parity_steps
    while len(batches) < n:
        before = len(batches)
        for b in ds:
            batches.append(b)
            if len(batches) == n:
                break
        if len(batches) == before:
            raise StageError(f"{shards}: the train split holds fewer than {p.parity_batch} frames")
    lidar_size = tuple(batches[0]["lidar"].shape[-2:])
    cfg = get_config(
        "tiny",
        lidar_size=lidar_size,
        lidar_channels=batches[0]["lidar"].shape[1],
        camera_size=tuple(batches[0]["camera"].shape[1:3]),
    )
    torch.manual_seed(0)
    ref = build_model(cfg)
    models = {"cpu": ref, "device": copy.deepcopy(ref).to(dev)}
    tc = _train_config(lr=1e-3)
    opts = {k: make_optimizer(m, tc, n) for k, m in models.items()}
    losses: dict[str, list[float]] = {"cpu": [], "device": []}
    norm_diff = 0.0
    for i, batch in enumerate(batches):
        noise = None
        for key, where in (("cpu", "cpu"), ("device", dev)):
            lidar, valid = normalize_lidar(batch["lidar"].to(where), stats)
            camera = normalize_camera(
                batch["camera"].to(where), batch["camera_valid"].to(where), stats
            )
            if key == "cpu":
                cpu_inputs = (lidar, camera)
                # The masks are drawn once, on the CPU, and reused: the device's generator
                # would draw other numbers (the training loop draws them on the device).
                noise = torch.rand(
                    lidar.shape[0], cfg.num_patches,
                    generator=torch.Generator().manual_seed(1000 + i),
                )  # fmt: skip
            else:
                norm_diff = max(
                    norm_diff,
                    float((lidar.cpu() - cpu_inputs[0]).abs().max()),
                    float((camera.cpu() - cpu_inputs[1]).abs().max()),
                )
            model, (opt, sched) = models[key], opts[key]
            out = model(lidar, valid, camera, noise=noise.to(where))
            opt.zero_grad(set_to_none=True)
            out.loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
            opt.step()
            sched.step()
            losses[key].append(float(out.loss))
    rel = [abs(a - b) / abs(a) for a, b in zip(losses["cpu"], losses["device"], strict=True)]
    st.put("losses_cpu", losses["cpu"])
    st.put("losses_device", losses["device"])
    st.put("max_rel_diff", max(rel))
    st.put("rtol", PARITY_RTOL)
    st.put("normalisation_max_abs_diff", norm_diff)
    if max(rel) > PARITY_RTOL:
        worst = max(range(n), key=lambda k: rel[k])
        raise StageError(
            f"losses differ beyond {PARITY_RTOL}: step {worst + 1}: cpu {losses['cpu'][worst]:.6g} "
            f"vs {dev} {losses['device'][worst]:.6g} (relative {rel[worst]:.2e})"
        )
    if norm_diff > 1e-5:
        raise StageError(f"normalisation on {dev} differs from the CPU's by {norm_diff:.2e}")


# ---- ddp_resume -------------------------------------------------------------------------------


def _torchrun() -> list[str]:
    return [
        sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "1",
        "--master-addr", "127.0.0.1", "--master-port", str(free_port()),
    ]  # fmt: skip


def stage_ddp_resume(st: Stage) -> None:
    import torch

    from mf360.train.checkpoint import load_checkpoint

    p, dev = st.plan, st.device
    shards = st.check_shards()
    runs = st.work / "ddp"
    config = {
        "shards_dir": str(shards),
        "preset": "tiny",
        "max_steps": p.ddp_steps,
        "epochs": 100,
        "batch_size": p.ddp_batch,
        "checkpoint_every": max(1, p.ddp_steps // 4),
        "num_workers": p.ddp_workers,
        "device": dev,
        "val_max_batches": 1,
        "log_every": 5,
        "seed": 3,
        "overwrite": True,
    }
    st.put("config", config)
    st.put("backend", "nccl" if dev.startswith("cuda") else "gloo")

    def worker(name: str, kill_at: int = 0, nccl_check: bool = False) -> float:
        spec = {
            "config": {**config, "out_dir": str(runs / name)},
            "kill_at": kill_at,
            "marker": str(runs / f"{name}.killed"),
            "result": str(runs / f"{name}.json"),
            "nccl_check": nccl_check,
        }
        Path(spec["marker"]).unlink(missing_ok=True)
        cmd = [*_torchrun(), str(Path(__file__).resolve()), "--_train-worker", json.dumps(spec)]
        t0 = time.perf_counter()
        if not kill_at:
            run_process(cmd, st.left_s() - 2, f"torchrun {name}")
            return time.perf_counter() - t0
        print(f"$ {' '.join(cmd)}", flush=True)
        log = open(runs / f"{name}.log", "w")
        proc = subprocess.Popen(cmd, cwd=REPO, env=child_env(), stdout=log, stderr=subprocess.STDOUT, start_new_session=True)  # fmt: skip
        try:
            while not Path(spec["marker"]).exists():
                if proc.poll() is not None:
                    raise StageError(
                        f"torchrun {name}: exited {proc.returncode} before step {kill_at}"
                    )
                if st.left_s() < 5:
                    raise StageError(f"torchrun {name}: step {kill_at} not reached in time")
                time.sleep(0.05)
        finally:
            kill_group(proc)  # SIGKILL to torchrun, its worker and the loader processes
            log.close()
            sys.stdout.write((runs / f"{name}.log").read_text())
        return time.perf_counter() - t0

    runs.mkdir(parents=True, exist_ok=True)
    st.put("straight_s", worker("straight", nccl_check=True))
    nccl = json.loads((runs / "straight.json").read_text())
    st.put("process_group", nccl)
    st.put("killed_s", worker("killed", kill_at=p.ddp_steps // 2))
    killed_at = load_checkpoint(runs / "killed")["step"]
    st.put("killed_at_step", killed_at)
    t0 = time.perf_counter()
    run_process(
        [*_torchrun(), "-m", "mf360", "train", "--out", str(runs / "killed"), "--resume", "--quiet", "--no-tensorboard"],
        st.left_s() - 2,
        "torchrun mf360 train --resume",
    )  # fmt: skip
    st.put("resume_s", time.perf_counter() - t0)
    states = {k: load_checkpoint(runs / k) for k in ("straight", "killed")}

    def compare(a: dict, b: dict) -> dict[str, Any]:
        ma, mb = a["model"], b["model"]
        diff = max(float((ma[k].float() - mb[k].float()).abs().max()) for k in ma)
        return {
            "steps": [a["step"], b["step"]],
            "weights_identical": ma.keys() == mb.keys() and all(torch.equal(ma[k], mb[k]) for k in ma),
            "weights_max_abs_diff": diff,
            "train_loss_identical": [r["train_loss"] for r in a["history"]]
            == [r["train_loss"] for r in b["history"]],
        }  # fmt: skip

    resumed = compare(states["killed"], states["straight"])
    st.put("resumed_vs_straight", resumed)
    repeat: dict[str, Any] = {}
    if not (resumed["weights_identical"] and resumed["train_loss_identical"]):
        # Which is at fault: the resume, or kernels that differ from run to run?
        st.put("repeat_s", worker("repeat"))
        repeat = compare(load_checkpoint(runs / "repeat"), states["straight"])
        st.put("repeat_vs_straight", repeat)
    if not nccl.get("grads_equal"):
        raise StageError(
            f"DDP over {nccl.get('backend')}: gradients differ from the plain model's ({nccl})"
        )
    if not 0 < killed_at < p.ddp_steps:
        raise StageError(f"the run was killed at step {killed_at}, not part-way")
    if resumed["steps"] != [p.ddp_steps, p.ddp_steps]:
        raise StageError(f"steps after resume {resumed['steps']}, expected {p.ddp_steps}")
    if not (resumed["weights_identical"] and resumed["train_loss_identical"]):
        why = (
            "two uninterrupted runs differ too (nondeterministic kernels)"
            if not repeat.get("weights_identical")
            else "two uninterrupted runs are identical, so the resume is at fault"
        )
        raise StageError(
            f"resumed run differs from the uninterrupted one (weights max |diff| "
            f"{resumed['weights_max_abs_diff']:.3g}); {why}"
        )


def train_worker(spec_json: str) -> None:
    """Under torchrun: check the process group and DDP, then train as the spec says.

    With `kill_at`, the hook writes a marker once the checkpoint of that step is on disk and
    waits; the stage then SIGKILLs torchrun's whole process group (a real kill, at a known step).
    """
    import torch
    import torch.distributed as dist

    from mf360.train import DistContext, TrainConfig, TrainHooks, train

    spec = json.loads(spec_json)
    ctx = DistContext.from_env(os.environ)
    cfg = TrainConfig(**spec["config"])
    if spec["nccl_check"]:
        cuda = cfg.device == "cuda"
        backend = "nccl" if cuda else "gloo"
        device = torch.device("cuda", ctx.local_rank) if cuda else torch.device("cpu")
        if cuda:
            torch.cuda.set_device(device)
        dist.init_process_group(backend, rank=ctx.rank, world_size=ctx.world_size)
        t = torch.full((4,), float(ctx.rank + 1), device=device)
        dist.all_reduce(t)
        from torch.nn.parallel import DistributedDataParallel

        from mf360.model import build_model

        torch.manual_seed(0)
        plain = build_model("tiny", lidar_size=(64, 256), camera_size=(64, 256)).to(device)
        wrapped = DistributedDataParallel(
            copy.deepcopy(plain),
            device_ids=[device.index] if cuda else None,
            broadcast_buffers=False,
        )
        inputs = _random_inputs(plain.config, 2, str(device))
        grads = []
        for model in (plain, wrapped):
            out = model(*inputs, generator=torch.Generator(device=device).manual_seed(0))
            out.loss.backward()
            module = model.module if hasattr(model, "module") else model
            grads.append([q.grad for q in module.parameters() if q.grad is not None])
        # World size 1: the all-reduced mean gradient is the rank's own (bit for bit unless a
        # backward kernel is nondeterministic, hence the tolerance beside the exact flag).
        pairs = list(zip(grads[0], grads[1], strict=True))
        identical = len(grads[0]) == len(grads[1]) and all(torch.equal(a, b) for a, b in pairs)
        diff = max(float((a - b).abs().max()) for a, b in pairs)
        scale = max(float(a.abs().max()) for a, _ in pairs)
        result = {
            "backend": dist.get_backend(),
            "world_size": dist.get_world_size(),
            "all_reduce_ok": bool(torch.all(t == float(ctx.world_size * (ctx.world_size + 1) / 2))),
            "grads_identical": bool(identical),
            "grads_max_abs_diff": diff,
            "grads_equal": bool(identical or diff <= 1e-5 * scale),
        }
        dist.destroy_process_group()
        Path(spec["result"]).write_text(json.dumps(result))

    class Kill(TrainHooks):
        def on_checkpoint(self, path: Path, step: int) -> None:
            if spec["kill_at"] and step == spec["kill_at"]:
                Path(spec["marker"]).write_text(str(step))
                time.sleep(3600)

    train(cfg, ctx, Kill())


# ---- cuda_cli, compile ----------------------------------------------------------------------


def stage_cuda_cli(st: Stage) -> None:
    p, dev = st.plan, st.device
    shards = st.check_shards()
    base = st.work / "cli"
    common = ["--max-steps", str(p.cli_steps), "--batch-size", "2", "--device", dev, "--val-max-batches", "1", "--overwrite", "--quiet", "--no-tensorboard", "--workers", "1"]  # fmt: skip
    t0 = time.perf_counter()
    st.mf360(["train", str(shards), "--out", str(base / "run"), *common], "mf360 train --device " + dev)  # fmt: skip
    st.mf360(["train", str(shards), "--out", str(base / "lidar"), "--fusion", "none", *common], "mf360 train --fusion none")  # fmt: skip
    st.put("train_s", time.perf_counter() - t0)
    t0 = time.perf_counter()
    st.mf360(["evaluate", str(base / "run"), str(shards), "--lidar-only", str(base / "lidar"), "--device", dev, "--no-chamfer", "--mask-seeds", "0", "--max-frames", "4", "--batch-size", "4", "--out", str(base / "eval"), "--quiet"], "mf360 evaluate --device " + dev)  # fmt: skip
    st.put("evaluate_s", time.perf_counter() - t0)
    report = json.loads((base / "eval" / "eval.json").read_text())
    inputs = sorted({name for split in report["results"].values() for name in split})
    st.put("evaluate_inputs", inputs)
    st.put("evaluate_results", report["results"])
    from mf360.train.eval.inputs import INPUTS

    missing = [n for n in INPUTS if n not in inputs]
    if missing:
        raise StageError(f"mf360 evaluate --device {dev}: inputs missing from eval.json: {missing}")
    t0 = time.perf_counter()
    st.mf360(["finetune", str(shards), "--out", str(base / "ft"), "--init", str(base / "run"), "--device", dev, "--max-steps", str(p.cli_steps), "--batch-size", "2", "--log-every", "1", "--overwrite", "--quiet"], "mf360 finetune --device " + dev)  # fmt: skip
    st.put("finetune_s", time.perf_counter() - t0)
    history = base / "ft" / "history.csv"
    if not (base / "ft" / "finetune.pt").is_file() or not history.is_file():
        raise StageError(
            f"mf360 finetune --device {dev}: no finetune.pt / history.csv in {base / 'ft'}"
        )
    with open(history, newline="") as fh:
        rows = list(csv.DictReader(fh))
    st.put("finetune_history", rows[-3:])


def _steps_csv(run: Path) -> list[dict[str, float]]:
    with open(run / "steps.csv", newline="") as fh:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(fh)]


def stage_compile(st: Stage) -> None:
    """`torch.compile` as `mf360 train --compile` applies it, timed in this process, then the flag.

    In this process: the bf16 training step of `compile_preset` at 64 x 1024 on tensors in memory,
    eager and compiled from the same weights, inputs and masks: the compiled first step (the
    compilation) and later steps against eager, and their losses. Then `mf360 train --compile`
    on the check shards, end to end (its kernels mostly come from inductor's cache by then).
    """
    import torch

    from mf360.model import build_model, get_config

    p, dev = st.plan, st.device
    shards = st.check_shards()
    st.put("backend_override", p.compile_env.get("TORCH_COMPILE_OVERRIDE_BACKENDS"))
    st.put("preset", p.compile_preset)
    st.put("batch", p.compile_batch)
    size = p.throughput_size
    torch.manual_seed(0)
    cfg = get_config(p.compile_preset, lidar_size=size, camera_size=size)
    eager_model = build_model(cfg).to(dev).train()
    compiled_model = torch.compile(copy.deepcopy(eager_model))
    inputs = _random_inputs(cfg, p.compile_batch, dev)
    bf16 = dev.startswith("cuda")
    figures: dict[str, Any] = {}
    for name, model in (("eager", eager_model), ("compiled", compiled_model)):
        step = _step_fn(model, inputs, dev, bf16=bf16)
        t0 = time.perf_counter()
        losses = [float(step(0))]
        _synchronize(dev)
        first = time.perf_counter() - t0
        times = []
        for i in range(1, p.compile_steps):
            t0 = time.perf_counter()
            losses.append(float(step(i)))
            _synchronize(dev)
            times.append(time.perf_counter() - t0)
        figures[name] = {
            "first_step_s": first,
            "step_s": median(times) if times else None,
            "losses": losses,
        }
        st.put(name, figures[name])
    st.put("compile_s", figures["compiled"]["first_step_s"] - figures["eager"]["first_step_s"])
    if figures["eager"]["step_s"] and figures["compiled"]["step_s"]:
        st.put("speedup", figures["eager"]["step_s"] / figures["compiled"]["step_s"])
    a, b = figures["eager"]["losses"], figures["compiled"]["losses"]
    rel = max(abs(x - y) / abs(x) for x, y in zip(a, b, strict=True))
    st.put("losses_max_rel_diff", rel)

    run = st.work / "compile" / "cli"
    t0 = time.perf_counter()
    st.mf360(["train", str(shards), "--out", str(run), "--preset", p.compile_preset, "--max-steps", "3", "--batch-size", str(p.compile_batch), "--device", dev, "--val-split", "", "--log-every", "1", "--workers", "0", "--compile", "--overwrite", "--quiet", "--no-tensorboard"], "mf360 train --compile", env=p.compile_env)  # fmt: skip
    rows = _steps_csv(run)
    st.put("cli", {"wall_s": time.perf_counter() - t0, "losses": [r["train_loss"] for r in rows]})
    if not rows or not all(math.isfinite(r["train_loss"]) for r in rows):
        raise StageError(f"mf360 train --compile: losses {[r['train_loss'] for r in rows]}")
    # The same arithmetic, fused and reordered (bf16 on CUDA): agreement to a few %.
    if not all(math.isfinite(x) for x in b) or rel > 0.05:
        raise StageError(f"compiled losses {b} vs eager {a}: relative difference {rel:.3g} > 0.05")


# ---- throughput ---------------------------------------------------------------------------


def _is_oom(err: BaseException) -> bool:
    import torch

    return isinstance(err, torch.cuda.OutOfMemoryError) or "out of memory" in str(err)


def stage_throughput(st: Stage) -> None:
    import torch
    from bench_model import gpu_peak_tflops, step_flops

    from mf360.model import build_model, get_config

    p, dev = st.plan, st.device
    cuda = dev.startswith("cuda")
    peak = gpu_peak_tflops("cuda:0", "bf16") if cuda else None
    st.put("peak_bf16_tflops", peak)
    st.put("input", list(p.throughput_size))
    results: dict[str, Any] = {}
    for preset in p.throughput_presets:
        if st.left_s() < 20:
            results[preset] = {"skipped": "no time left"}
            st.put("presets", results)
            continue
        torch.manual_seed(0)
        size = p.throughput_size
        cfg = get_config(preset, lidar_size=size, camera_size=size)
        model = build_model(cfg).to(dev).train()
        # FLOPs of one forward + backward, counted at batch 2 (they scale with the batch).
        inputs2 = _random_inputs(cfg, 2, dev)

        def fwd_bwd(inputs: tuple = inputs2, model: Any = model) -> None:
            with torch.autocast("cuda" if cuda else "cpu", dtype=torch.bfloat16):
                out = model(*inputs, generator=torch.Generator(device=dev).manual_seed(0))
            out.loss.backward()
            model.zero_grad(set_to_none=True)

        counted, attention = step_flops(fwd_bwd)
        flops_per_sample = (counted + attention) / 2
        entry: dict[str, Any] = {
            "gflop_per_sample": flops_per_sample / 1e9,
            "attention_gflop_per_sample_analytic": attention / 2 / 1e9,
            "batches": {},
        }
        results[preset] = entry
        batch, t_start = p.batch_start, time.perf_counter()
        step = None
        while batch <= p.batch_max:
            try:
                step = None  # the previous batch's optimiser state and inputs go first
                _reset_peak(dev)
                step = _step_fn(model, _random_inputs(cfg, batch, dev), dev, bf16=True)
                step(0)
                _synchronize(dev)
                first = _timed(step, dev, 2)
                repeats = max(3, min(20, int(2.0 / max(min(first), 1e-3))))
                times = _timed(step, dev, repeats)
            except RuntimeError as err:
                if not _is_oom(err):
                    raise
                entry["oom_at_batch"] = batch
                step = None  # frees the failed batch's optimiser state and inputs
                break
            finally:
                model.zero_grad(set_to_none=True)
            s = median(times)
            rate = flops_per_sample * batch / s
            entry["batches"][str(batch)] = {
                "step_s": s,
                "samples_per_s": batch / s,
                "tflops": rate / 1e12,
                "mfu": rate / (peak * 1e12) if peak else None,
                "peak_memory_gib": _peak_gib(dev),
            }
            entry["fits_batch"] = batch
            st.put("presets", results)
            if time.perf_counter() - t_start > p.search_cap_s:
                entry["search_stopped"] = f"time cap {p.search_cap_s:.0f} s"
                break
            batch *= 2
        best = max(entry["batches"].values(), key=lambda r: r["samples_per_s"], default=None)
        if best is not None:
            entry["best_samples_per_s"] = best["samples_per_s"]
            entry["best_mfu"] = best["mfu"]
        step = fwd_bwd = model = None  # the closures hold the model and its optimiser
        if cuda:
            torch.cuda.empty_cache()
        st.put("presets", results)


def _epochs_for(steps: int, train_frames: int, batch: int, workers: int) -> int:
    """Epochs enough for `steps` (each loader stream drops its last partial batch)."""
    per_epoch = max(1, train_frames // batch - max(workers, 1))
    return -(-steps // per_epoch) + 1


def stage_loader(st: Stage) -> None:
    """The training loop on real shards (loader, normalisation on the device) vs synthetic tensors.

    Per preset, at the same batch: the bare bf16 step on random tensors in memory, then
    `mf360.train.train` on the world's shards with `loader_workers` loader processes. The loop's
    rate is read per logging interval (every 5 steps); the median interval is the steady state
    (an epoch start respawns the loader processes, which the session rate includes).
    """
    import torch

    from mf360.model import build_model, get_config
    from mf360.train import StepLog, TrainHooks, train

    p, dev = st.plan, st.device
    width = p.loader_width or p.width
    shards = st.work / f"shards_{width}"
    if not (shards / "manifest.json").is_file():
        raise StageError(
            f"{shards}: no shards for the loader check (the world stage did not finish)"
        )
    manifest = json.loads((shards / "manifest.json").read_text())
    train_frames = int(manifest["splits"]["train"]["frames"])
    fits = {}
    tp = st.out / "stages" / "throughput.json"
    if tp.is_file():
        fits = {
            k: v.get("fits_batch") for k, v in json.loads(tp.read_text()).get("presets", {}).items()
        }
    st.put("shards", str(shards))
    st.put("train_frames", train_frames)
    st.put("workers", p.loader_workers)
    results: dict[str, Any] = {}
    slow = []

    class Intervals(TrainHooks):
        def __init__(self) -> None:
            self.logs: list[StepLog] = []

        def on_step(self, log: StepLog) -> None:
            self.logs.append(log)

    for preset in p.throughput_presets:
        if st.left_s() < 20:
            results[preset] = {"skipped": "no time left"}
            continue
        batch = min(p.loader_batch, fits.get(preset) or p.loader_batch)
        manifest_sizes = manifest["tensors"]
        size = tuple(manifest_sizes["range_m"]["shape"])
        cam = tuple(manifest_sizes["camera"]["shape"][:2])
        torch.manual_seed(0)
        cfg = get_config(preset, lidar_size=size, camera_size=cam)
        model = build_model(cfg).to(dev).train()
        # bf16 autocast where the loop uses it (CUDA only, `TrainConfig.amp`).
        step = _step_fn(model, _random_inputs(cfg, batch, dev), dev, bf16=dev.startswith("cuda"))
        step(0)
        synthetic = batch / median(_timed(step, dev, max(3, p.timed_repeats)))
        del model, step
        if dev.startswith("cuda"):
            torch.cuda.empty_cache()
        hooks = Intervals()
        cfg_run = _train_config(
            shards_dir=str(shards),
            out_dir=str(st.work / "loader" / preset),
            preset=preset,
            batch_size=batch,
            max_steps=p.loader_steps,
            epochs=_epochs_for(p.loader_steps, train_frames, batch, p.loader_workers),
            num_workers=p.loader_workers,
            val_split=None,
            device=dev,
            overwrite=True,
            log_every=max(1, min(5, p.loader_steps // 2)),
        )
        result = train(cfg_run, hooks=hooks)
        steady = median([log.samples_per_s for log in hooks.logs[1:]] or [result.samples_per_s])
        row = {
            "batch": batch,
            "synthetic_samples_per_s": synthetic,
            "real_samples_per_s": result.samples_per_s,
            "real_steady_samples_per_s": steady,
            "data_wait_frac": result.data_wait_frac,
            "steady_data_wait_frac": median([log.data_wait_frac for log in hooks.logs[1:]] or [result.data_wait_frac]),
            "real_vs_synthetic": result.samples_per_s / synthetic,
            "steady_vs_synthetic": steady / synthetic,
            # Keeps up: the steady loop within 10 % of the bare step (its own work included).
            "keeps_up": bool(steady >= 0.9 * synthetic),
        }  # fmt: skip
        if not row["keeps_up"]:
            slow.append(preset)
        results[preset] = row
        st.put("presets", results)
    st.put("presets", results)
    st.put("slow_presets", slow)


# ---- experiment -----------------------------------------------------------------------------


def _experiment_plan(p: Plan, steps: int, splits: tuple[str, ...], train_frames: int) -> Any:
    """The demo's `ExperimentPlan` at GPU scale: its train / evaluate arguments."""
    from mf360.train.experiment import ExperimentPlan

    epochs = _epochs_for(steps, train_frames, p.batch_size, p.train_workers)

    sequences, frames, image = p.world
    return ExperimentPlan(
        sequences=sequences,
        frames=frames,
        image_size=image,
        width=p.width,
        epochs=epochs,  # enough for `steps`; --max-steps ends the run and the cosine anneals over it
        batch_size=p.batch_size,
        preset=p.preset,
        lr=p.lr,
        warmup_steps=p.warmup_steps,
        # The demo's locality bias; later options win over the plan's `--device cpu`. No
        # validation per epoch: `mf360 evaluate` scores val and test at the end.
        train_extra=(
            "--fusion-locality",
            "1.0",
            "--device",
            p.device,
            "--max-steps",
            str(steps),
            "--workers",
            str(p.train_workers),
            "--val-split",
            "",
            "--no-tensorboard",
            "--quiet",
        ),
        mask_seeds=tuple(int(s) for s in p.mask_seeds.split(",")),
        eval_splits=splits,
        chamfer=False,  # open3d is not on the GPU machine
    )


def stage_experiment(st: Stage) -> None:
    from mf360.demo import MODEL  # the demo's model: both models get its options
    from mf360.train import EvalReport
    from mf360.train.experiment import combine_reports, result_table

    p = st.plan
    shards = st.work / f"shards_{p.width}"
    if not (shards / "manifest.json").is_file():
        raise StageError(f"{shards}: no shards (the world stage did not finish)")
    manifest = json.loads((shards / "manifest.json").read_text())
    splits = tuple(s for s, v in manifest["splits"].items() if s != "train" and v.get("frames"))
    st.put("world", {"sequences_frames_image": list(p.world), "width": p.width, "splits": {k: v.get("frames") for k, v in manifest["splits"].items()}})  # fmt: skip
    runs = st.work / "exp"
    out = st.out / "experiment"
    out.mkdir(parents=True, exist_ok=True)

    # A pilot of the fusion model (the slower one) over two epochs measures the step time and,
    # from its wall time, what each epoch end costs (the checkpoint: 127 MB for `small`); the
    # budget then fixes one step count for every model and seed.
    train_frames = int(manifest["splits"]["train"]["frames"])
    per_epoch = max(1, train_frames // p.batch_size - max(p.train_workers, 1))
    pilot_steps = max(p.pilot_steps, 2 * per_epoch) if p.device != "cpu" else p.pilot_steps
    pilot = _experiment_plan(p, pilot_steps, splits, train_frames)
    t0, started = time.perf_counter(), time.time()
    st.mf360(pilot.train_args(shards, runs / "pilot", "token", 0, MODEL), "pilot run")
    pilot_wall = time.perf_counter() - t0
    # The run writes config.json once set up, just before its first step: the start-up cost.
    startup_s = min(
        pilot_wall, max(0.0, (runs / "pilot" / "config.json").stat().st_mtime - started)
    )
    rows = _steps_csv(runs / "pilot")
    rates = [r["samples_per_s"] for r in rows[1:]] or [rows[-1]["samples_per_s"]]
    step_s = p.batch_size / median(rates)
    with open(runs / "pilot" / "metrics.csv", newline="") as fh:
        epoch_ends = max(1, len(list(csv.DictReader(fh))))
    epoch_end_s = max(0.0, (pilot_wall - startup_s - pilot_steps * step_s) / epoch_ends)
    n_runs = 2 * len(p.seeds)
    evals = len(p.seeds)
    train_s = st.left_s() - p.eval_reserve_s * evals / 2 - 10.0
    per_run_s = train_s / n_runs - startup_s
    steps = int(per_run_s / (step_s + epoch_end_s / per_epoch))
    steps = max(p.min_steps, min(p.max_steps, steps))
    st.put("pilot", {"steps": pilot_steps, "wall_s": pilot_wall, "startup_s": startup_s, "step_s": step_s, "epoch_end_s": epoch_end_s, "steps_per_epoch": per_epoch})  # fmt: skip
    st.put("steps", steps)
    st.put("samples_per_run", steps * p.batch_size)
    st.put("planned_run_s", startup_s + steps * (step_s + epoch_end_s / per_epoch))
    plan = _experiment_plan(p, steps, splits, train_frames)
    st.put("plan", {k: v for k, v in asdict(plan).items() if k != "finetune"})

    # Seed by seed, trained and evaluated: a timeout keeps the seeds that were done.
    trained: dict[str, Any] = {}
    reports = {}
    for seed in p.seeds:
        for kind in ("token", "none"):
            run = runs / f"{'fusion' if kind == 'token' else 'lidar'}-seed{seed}"
            t0 = time.perf_counter()
            st.mf360(plan.train_args(shards, run, kind, seed, MODEL), f"train {run.name}")
            with open(run / "metrics.csv", newline="") as fh:
                metrics = list(csv.DictReader(fh))
            trained[run.name] = {
                "wall_s": time.perf_counter() - t0,
                "final": metrics[-1] if metrics else None,
            }
            st.put("runs", trained)
        fusion, lidar = runs / f"fusion-seed{seed}", runs / f"lidar-seed{seed}"
        t0 = time.perf_counter()
        st.mf360([*plan.evaluate_args(fusion, lidar, shards, fusion), "--device", p.device, "--quiet"], f"evaluate seed {seed}")  # fmt: skip
        trained[fusion.name]["evaluate_s"] = time.perf_counter() - t0
        report = json.loads((fusion / "eval.json").read_text())
        reports[seed] = report
        (out / f"eval-seed{seed}.json").write_text(json.dumps(report, indent=1))
        table = result_table(combine_reports([report], [seed]))
        (out / f"table-seed{seed}.md").write_text(table + "\n")
        print(table, flush=True)
        st.put("runs", trained)
        summary = training_seed_summary(
            {s: EvalReport.from_json(r).results for s, r in reports.items()}
        )
        st.put("results", summary)
        text = summary_markdown(summary, p)
        (out / "table.md").write_text(text + "\n")
        st.put("table_md", text)
        st.put("headline", headline(summary))
    print(text, flush=True)


def training_seed_summary(per_seed: dict[int, dict]) -> dict[str, Any]:
    """mean ± std (ddof 1) over training seeds of each seed's mean over mask seeds.

    Args:
        per_seed: seed -> results[split][input][metric] (an `EvalReport.results`).

    Returns:
        {"training_seeds": [...], "mean": r[split][input][metric], "std": ...,
        "per_training_seed": r[split][input][metric] -> [one value per seed]}.
    """
    from mf360.train.eval.report import mean_std

    seeds = sorted(per_seed)
    first = per_seed[seeds[0]]
    per: dict[str, Any] = {}
    mean: dict[str, Any] = {}
    std: dict[str, Any] = {}
    for split, inputs in first.items():
        for name, metrics in inputs.items():
            for metric in metrics:
                values = [
                    per_seed[s].get(split, {}).get(name, {}).get(metric, math.nan) for s in seeds
                ]
                values = [math.nan if v is None else float(v) for v in values]
                m, d = mean_std(values)
                per.setdefault(split, {}).setdefault(name, {})[metric] = values
                mean.setdefault(split, {}).setdefault(name, {})[metric] = m
                std.setdefault(split, {}).setdefault(name, {})[metric] = d
    return {"training_seeds": seeds, "mean": mean, "std": std, "per_training_seed": per}


def headline(summary: dict[str, Any]) -> dict[str, Any]:
    """Per split, masked range MAE: fusion (own camera) vs LiDAR-only vs interpolation."""
    out = {}
    metric = "range_mae_masked_m"
    for split, inputs in summary["mean"].items():
        std = summary["std"][split]
        get = {
            k: inputs.get(k, {}).get(metric) for k in ("camera", "lidar_only", "interp_baseline")
        }
        if any(v is None or not math.isfinite(v) for v in get.values()):
            continue
        diff = [
            a - b
            for a, b in zip(
                summary["per_training_seed"][split]["camera"][metric],
                summary["per_training_seed"][split]["lidar_only"][metric],
                strict=True,
            )
        ]
        from mf360.train.eval.report import mean_std

        d_mean, d_std = mean_std(diff)
        out[split] = {
            "fusion_m": get["camera"],
            "fusion_std_m": std["camera"][metric],
            "lidar_only_m": get["lidar_only"],
            "lidar_only_std_m": std["lidar_only"][metric],
            "interp_baseline_m": get["interp_baseline"],
            "fusion_over_lidar_only": get["camera"] / get["lidar_only"],
            "fusion_minus_lidar_only_m": d_mean,
            "fusion_minus_lidar_only_std_m": d_std,
            # DESIGN.md: a gain counts when it exceeds twice the spread over training seeds.
            "fusion_gain_counts": bool(d_mean < 0 and -d_mean > 2 * d_std),
            "fusion_beats_interp": bool(get["camera"] < get["interp_baseline"]),
            "lidar_only_beats_interp": bool(get["lidar_only"] < get["interp_baseline"]),
        }
    return out


def summary_markdown(summary: dict[str, Any], p: Plan) -> str:
    from mf360.train.eval.inputs import INPUTS

    metrics = (("ms_ssim_masked", "MS-SSIM, masked px (higher better)"), ("range_mae_masked_m", "range MAE, masked px [m]"))  # fmt: skip
    splits = list(summary["mean"])
    lines = [
        f"preset {p.preset}, fusion token vs LiDAR-only, training seeds "
        f"{', '.join(map(str, summary['training_seeds']))}: mean ± std over training seeds of "
        f"each seed's mean over mask seeds {p.mask_seeds}",
        "",
        "| metric | input | " + " | ".join(splits) + " |",
        "| --- | --- |" + " ---: |" * len(splits),
    ]
    for metric, label in metrics:
        for name in INPUTS:
            cells = []
            for s in splits:
                m = summary["mean"][s].get(name, {}).get(metric)
                d = summary["std"][s].get(name, {}).get(metric)
                cells.append("" if m is None or not math.isfinite(m) else f"{m:.3f} ± {d:.3f}")
            if any(cells):
                lines.append(f"| {label} | `{name}` | " + " | ".join(cells) + " |")
    return "\n".join(lines)


STAGE_FUNCTIONS = {
    "env": stage_env,
    "data": stage_data,
    "world": stage_world,
    "bf16_paper": stage_bf16_paper,
    "parity": stage_parity,
    "ddp_resume": stage_ddp_resume,
    "cuda_cli": stage_cuda_cli,
    "compile": stage_compile,
    "throughput": stage_throughput,
    "loader": stage_loader,
    "experiment": stage_experiment,
}


def run_stage_child(name: str, plan: Plan, out: Path, work: Path, deadline: float) -> int:
    """Run one stage in this process; its figures go to OUT/stages/NAME.json. Exit status 0: pass."""
    st = Stage(name, plan, out, work, deadline)
    st.flush()
    if name == "compile":
        os.environ.update(plan.compile_env)  # read when torch._dynamo is imported
    # Tests simulate a hung stage: MF360_GPU_CHECK_HANG=<stage> sleeps there past any timeout.
    if os.environ.get("MF360_GPU_CHECK_HANG") == name:
        time.sleep(3600)
    try:
        STAGE_FUNCTIONS[name](st)
    except StageError as err:
        st.put("error", str(err))
        print(f"FAIL {name}: {err}", flush=True)
        return 1
    except Exception as err:  # a bug or an unexpected library error: name it, keep going
        traceback.print_exc()
        st.put("error", f"{type(err).__name__}: {err}".splitlines()[0][:500])
        return 1
    return 0


# -- the parent side: the budget, the stages in turn, the report ----------------------------------


@dataclass
class Report:
    path: Path
    data: dict[str, Any] = field(default_factory=dict)

    def stage(self, name: str, result: dict[str, Any]) -> None:
        self.data["stages"][name] = _finite(result)
        self.write()

    def write(self) -> None:
        write_json(self.path, self.data)


class Runner:
    def __init__(self, plan: Plan, out: Path, work: Path, budget_s: float, smoke: bool) -> None:
        self.plan = plan
        self.out = out
        self.work = work
        self.smoke = smoke
        self.start = time.time()
        self.deadline = self.start + budget_s
        self.log = open(out / "gpu_check.log", "a", buffering=1)
        self.report = Report(
            out / "gpu_check.json",
            {
                "tool": "tools/gpu_check.py",
                "mode": "cpu_smoke" if smoke else "gpu",
                "command": " ".join(["python", *sys.argv]),
                "started": now_iso(),
                "budget_s": budget_s,
                "plan": asdict(plan),
                "stages": {},
            },
        )
        self.background: tuple[subprocess.Popen, float, float] | None = None

    def say(self, text: str) -> None:
        line = f"[{time.time() - self.start:6.1f} s] {text}"
        print(line, flush=True)
        self.log.write(line + "\n")

    def _spawn(self, name: str, deadline: float) -> subprocess.Popen:
        cmd = [sys.executable, str(Path(__file__).resolve()), "--_stage", name, "--out", str(self.out), "--work", str(self.work), "--_deadline", f"{deadline:.3f}"]  # fmt: skip
        if self.smoke:
            cmd.append("--cpu-smoke")
        if self.time_scale != 1.0:
            cmd += ["--time-scale", str(self.time_scale)]
        self.log.write(f"\n== {name} (ends by {deadline - self.start:.0f} s)\n$ {' '.join(cmd)}\n")
        self.log.flush()
        (self.out / "stages" / f"{name}.json").unlink(missing_ok=True)
        return subprocess.Popen(
            cmd, cwd=REPO, env=child_env(), stdout=self.log, stderr=subprocess.STDOUT,
            start_new_session=True,
        )  # fmt: skip

    def _collect(
        self, name: str, proc: subprocess.Popen, t0: float, timed_out: bool, limit: float
    ) -> dict:
        path = self.out / "stages" / f"{name}.json"
        figures = json.loads(path.read_text()) if path.is_file() else {}
        if timed_out:
            status = "timeout"
            figures.setdefault("error", f"still running after {limit:.0f} s, killed")
        elif proc.returncode == 0:
            status = "pass"
        else:
            status = "fail"
            figures.setdefault("error", f"exit status {proc.returncode} (see gpu_check.log)")
        result = {"status": status, "wall_s": time.time() - t0, "timeout_s": limit, **figures}
        self.report.stage(name, result)
        self.say(f"{name}: {status} in {result['wall_s']:.1f} s" + (f": {figures['error']}" if status != "pass" else ""))  # fmt: skip
        return result

    def run_stage(self, name: str) -> None:
        reserve = 0.0 if name == "experiment" else self.plan.experiment_reserve_s
        cap = self.plan.caps_s.get(name, math.inf)
        limit = min(cap, self.deadline - time.time() - reserve)
        if limit < 8:
            self.report.stage(name, {"status": "skipped", "reason": f"budget: {max(limit, 0):.0f} s left for it"})  # fmt: skip
            self.say(f"{name}: skipped (budget)")
            return
        t0 = time.time()
        proc = self._spawn(name, t0 + limit)
        try:
            proc.wait(timeout=limit + 5)
            timed_out = False
        except subprocess.TimeoutExpired:
            kill_group(proc)
            timed_out = True
        self._collect(name, proc, t0, timed_out, limit)

    def start_background(self) -> None:
        limit = min(self.plan.caps_s[BACKGROUND], self.deadline - time.time() - 30)
        t0 = time.time()
        self.background = (self._spawn(BACKGROUND, t0 + limit), t0, limit)
        self.say(f"{BACKGROUND}: started in the background (at most {limit:.0f} s)")

    def wait_background(self) -> None:
        if self.background is None:
            return
        proc, t0, limit = self.background
        self.background = None
        try:
            proc.wait(timeout=max(1.0, t0 + limit + 5 - time.time()))
            timed_out = False
        except subprocess.TimeoutExpired:
            kill_group(proc)
            timed_out = True
        self._collect(BACKGROUND, proc, t0, timed_out, limit)

    def run(self, stages: list[str]) -> int:
        self.say(f"gpu_check ({self.report.data['mode']}): {', '.join(stages)}; budget {self.deadline - self.start:.0f} s; out {self.out}, work {self.work}")  # fmt: skip
        try:
            for name in stages:
                env = self.report.data["stages"].get("env", {})
                if not self.smoke and env and env["status"] != "pass":
                    # No CUDA device (or no torch): every later stage would fail the same way.
                    reason = f"the env stage did not pass: {env.get('error')}"
                    self.report.stage(name, {"status": "skipped", "reason": reason})
                    continue
                if name in ("loader", "experiment"):
                    self.wait_background()
                self.run_stage(name)
                if name == "data" and BACKGROUND in self.wanted:
                    self.start_background()
            self.wait_background()
        finally:
            if self.background is not None:
                kill_group(self.background[0])
            stages_done = self.report.data["stages"]
            self.report.data["finished"] = now_iso()
            self.report.data["wall_s"] = time.time() - self.start
            self.report.data["passed"] = [
                k for k, v in stages_done.items() if v["status"] == "pass"
            ]
            self.report.data["not_passed"] = {
                k: v["status"] for k, v in stages_done.items() if v["status"] != "pass"
            }
            self.report.write()
            self.say(f"done in {time.time() - self.start:.0f} s: {len(self.report.data['passed'])} of {len(stages_done)} stages passed; {self.report.path}")  # fmt: skip
            self.log.close()
        return 0 if not self.report.data["not_passed"] else 1

    wanted: tuple[str, ...] = ()
    time_scale: float = 1.0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, default=None, help="results folder (default: $OUT, else ./gpu-check)")  # fmt: skip
    parser.add_argument("--work", type=Path, default=None, help="worlds, shards, runs (default: a folder in the temporary directory)")  # fmt: skip
    parser.add_argument("--cpu-smoke", action="store_true", help="every stage at toy size on the CPU")  # fmt: skip
    parser.add_argument("--budget-s", type=float, default=None, help="global wall-time budget (default: 525 on a GPU, 175 for --cpu-smoke)")  # fmt: skip
    parser.add_argument("--time-scale", type=float, default=1.0, help="multiply the budget and every stage's time limit (a loaded machine)")  # fmt: skip
    parser.add_argument("--stages", default=None, help=f"comma-separated subset of {','.join(STAGES)} (the data and world stages run when a later one needs them)")  # fmt: skip
    parser.add_argument("--_stage", dest="stage", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--_deadline", dest="deadline", type=float, default=None, help=argparse.SUPPRESS)  # fmt: skip
    parser.add_argument("--_train-worker", dest="train_worker", default=None, help=argparse.SUPPRESS)  # fmt: skip
    args = parser.parse_args(argv)
    if args.train_worker:
        train_worker(args.train_worker)
        return 0
    plan = SMOKE if args.cpu_smoke else GPU
    if args.time_scale != 1.0:
        k = args.time_scale
        plan = dataclasses.replace(
            plan,
            budget_s=plan.budget_s * k,
            experiment_reserve_s=plan.experiment_reserve_s * k,
            caps_s={name: cap * k for name, cap in plan.caps_s.items()},
            eval_reserve_s=plan.eval_reserve_s * k,
        )
    os.environ.update(plan.env)  # inherited by every process started
    out = args.out or Path(os.environ.get("OUT") or "gpu-check")
    work = args.work or Path(tempfile.gettempdir()) / ("mf360-gpu-smoke" if args.cpu_smoke else "mf360-gpu-check")  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    work.mkdir(parents=True, exist_ok=True)
    if args.stage:
        return run_stage_child(args.stage, plan, out, work, args.deadline or math.inf)
    stages = list(STAGES)
    if args.stages:
        asked = [s.strip() for s in args.stages.split(",") if s.strip()]
        unknown = [s for s in asked if s not in STAGES]
        if unknown:
            parser.error(f"--stages: unknown {unknown}; known: {', '.join(STAGES)}")
        needs_data = any(s not in ("env", "bf16_paper", "throughput") for s in asked)
        stages = [s for s in STAGES if s in asked or (s == "data" and needs_data)]
    runner = Runner(plan, out, work, args.budget_s or plan.budget_s, args.cpu_smoke)
    runner.time_scale = args.time_scale
    runner.report.data["time_scale"] = args.time_scale
    runner.wanted = (BACKGROUND,) if {"loader", "experiment"} & set(stages) else ()
    return runner.run(stages)


if __name__ == "__main__":
    sys.exit(main())
