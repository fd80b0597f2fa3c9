"""`mf360 train SHARDS_DIR`: train MaskedFusion360 on converted shards (one process or torchrun)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import click

from mf360.cli.options import PRESET, device_option


class _ProgressHooks:
    """tqdm progress bar and, when tensorboard is installed, TensorBoard scalars (rank 0 only)."""

    def __init__(self, out_dir: Path, tensorboard: bool) -> None:
        self.out_dir = out_dir
        self.bar: Any = None
        self.writer: Any = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                self.writer = None
            else:
                self.writer = SummaryWriter(str(out_dir / "tensorboard"))

    def on_start(self, info: dict[str, Any]) -> None:
        from tqdm import tqdm

        click.echo(
            f"training {info['parameters'] / 1e6:.2f} M parameters on {info['device']} x {info['world_size']}, "
            f"{info['total_steps']} steps ({', '.join(map(str, sorted(set(info['steps_per_epoch']))))} per epoch)"
            + (f", resuming at step {info['start_step']}" if info["start_step"] else "")
        )
        self.bar = tqdm(
            total=info["total_steps"],
            initial=info["start_step"],
            unit="step",
            desc="train",
            dynamic_ncols=True,
        )

    def on_batch(self, step: int, batch: dict[str, Any]) -> None:
        pass

    def on_step(self, log: Any) -> None:
        self.bar.update(log.step - self.bar.n)
        self.bar.set_postfix(
            epoch=log.epoch + 1,  # 1-based, like the epoch rows of metrics.csv
            loss=f"{log.loss:.4f}",
            lr=f"{log.lr:.2e}",
            samples_s=f"{log.samples_per_s:.1f}",
            refresh=False,
        )
        if self.writer is not None:
            self.writer.add_scalar("train/loss", log.loss, log.step)
            self.writer.add_scalar("train/lr", log.lr, log.step)
            self.writer.add_scalar("train/samples_per_s", log.samples_per_s, log.step)
            self.writer.add_scalar("train/data_wait_frac", log.data_wait_frac, log.step)

    def on_epoch(self, row: dict[str, Any]) -> None:
        parts = [
            f"{k}={row[k]:.4g}" if isinstance(row.get(k), float) else f"{k}={row.get(k)}"
            for k in ("epoch", "step", "train_loss", "val_loss", "ssim_full_input", "ssim_no_cam")
            if k in row
        ]
        self.bar.write("  ".join(parts))
        if self.writer is not None:
            for key, value in row.items():
                if key not in ("epoch", "step") and isinstance(value, (int, float)):
                    self.writer.add_scalar(f"epoch/{key}", value, row["step"])
            self.writer.flush()

    def on_checkpoint(self, path: Path, step: int) -> None:
        pass

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        if self.writer is not None:
            self.writer.close()


def warn_if_incomplete(shards_dir: Path, allow_incomplete: bool) -> dict[str, Any]:
    """Refuse an interrupted conversion (a one-line error) or, when allowed, warn with its counts.

    Returns:
        The manifest.
    """
    from mf360.shards.manifest import check_complete, read_manifest

    try:
        manifest = read_manifest(shards_dir)
        warning = check_complete(manifest, shards_dir, allow_incomplete)
    except ValueError as err:
        raise click.ClickException(str(err)) from None
    if warning:
        click.echo(warning, err=True)
    return manifest


def split_frames(shards_dir: Path, manifest: dict[str, Any], split: str, option: str) -> int:
    """Frames in `split`; a name the manifest lacks is a usage error naming the ones it has."""
    from mf360.shards.manifest import ManifestError, split_rows

    try:
        return split_rows(shards_dir, manifest, split)
    except ManifestError as err:
        raise click.BadParameter(str(err), param_hint=f"'{option}'") from None


@click.command(context_settings={"show_default": True})
@click.argument("shards_dir", type=click.Path(path_type=Path, file_okay=False, exists=True))
@click.option(
    "--out",
    "out_dir",
    type=click.Path(path_type=Path, file_okay=False),
    default=Path("run"),
    help="RUN_DIR for checkpoint.pt, metrics.csv, config.json.",
)
@click.option("--preset", type=PRESET, default="tiny", help="Model size (mf360.model.PRESETS).")
@click.option(
    "--fusion",
    type=click.Choice(["token", "cls", "none"]),
    default=None,
    help="Camera fusion (token: every LiDAR token attends; cls: CrossViT class token; none: LiDAR only). Default: the preset's.",
)
@click.option(
    "--norm-pix-loss", is_flag=True, help="Regress per-patch normalised targets (MAE option)."
)
@click.option("--mask-ratio", default=0.5, help="Fraction of LiDAR patches masked.")
@click.option(
    "--fusion-locality",
    "fusion_locality_patches",
    default=0.0,
    help="token fusion: bias the cross-attention to the camera tokens at the query's place (Gaussian sigma in patches; for --camera-mode panorama shards; 0: off).",
)
@click.option("--epochs", default=57, help="Passes over the train split (paper: 57).")
@click.option(
    "--max-steps",
    type=int,
    default=None,
    help="Stop after this many steps in total (smoke runs); the cosine then anneals over them.",
)
@click.option("--batch-size", default=8, help="Samples per step per process.")
@click.option("--lr", default=1e-4, help="Peak learning rate (AdamW).")
@click.option("--min-lr", default=0.0, help="Floor of the cosine schedule.")
@click.option(
    "--weight-decay", default=0.05, help="AdamW weight decay (not on biases, norms, tokens)."
)
@click.option("--warmup-steps", default=0, help="Linear warm-up steps before the cosine.")
@click.option("--grad-clip", default=1.0, help="Max gradient norm; 0 disables clipping.")
@click.option("--seed", default=0, help="Seeds model init, data order and masks.")
@device_option()
@click.option("--amp/--no-amp", default=True, help="bf16 autocast on CUDA.")
@click.option("--compile", "compile_", is_flag=True, help="torch.compile the model.")
@click.option("--num-workers", default=1, help="DataLoader worker processes per GPU/process.")
@click.option(
    "--shuffle-buffer",
    default=64,
    help="Rows in each loader stream's shuffle buffer (about 1 MB each at 64 x 1024).",
)
@click.option("--val-split", default="val", help="Split validated every epoch ('' for none).")
@click.option(
    "--val-max-batches",
    type=int,
    default=None,
    help="Validate on at most this many batches per process.",
)
@click.option(
    "--eval-batch-size",
    type=int,
    default=None,
    help="Validation batch size (default: --batch-size).",
)
@click.option(
    "--checkpoint-every",
    type=int,
    default=None,
    help="Also checkpoint every N steps (always at epoch ends).",
)
@click.option("--resume", is_flag=True, help="Continue RUN_DIR/checkpoint.pt exactly.")
@click.option("--overwrite", is_flag=True, help="Start afresh even if RUN_DIR holds a checkpoint.")
@click.option(
    "--allow-incomplete", is_flag=True, help="Train on the shards of an interrupted conversion."
)
@click.option("--log-every", default=10, help="Steps between progress updates.")
@click.option(
    "--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)."
)
@click.option(
    "--tensorboard/--no-tensorboard",
    default=True,
    help="Write RUN_DIR/tensorboard when tensorboard is installed.",
)
def command(
    shards_dir: Path,
    out_dir: Path,
    compile_: bool,
    grad_clip: float,
    val_split: str,
    threads: int | None,
    tensorboard: bool,
    **options: Any,
) -> None:
    """Train MaskedFusion360 on the shards in SHARDS_DIR.

    One process trains on one device; several GPUs or nodes run the same command under torchrun,
    which gives DistributedDataParallel (NCCL on GPU, gloo on CPU) with only rank 0 writing.

    \b
    Examples:
      mf360 train shards/ --out run/ --epochs 57
      mf360 train shards/ --out smoke/ --max-steps 20 --device cpu
      mf360 train shards/ --out run/ --resume
      torchrun --nproc-per-node 4 -m mf360 train shards/ --out run/ --batch-size 32
    """
    import torch

    from mf360.shards.dataset import DataError
    from mf360.shards.manifest import ManifestError
    from mf360.train.checkpoint import CheckpointError
    from mf360.train.config import TrainConfig
    from mf360.train.distributed import DistContext
    from mf360.train.loop import TrainError, TrainHooks, train

    if threads:
        torch.set_num_threads(threads)
    manifest = warn_if_incomplete(shards_dir, options["allow_incomplete"])
    if val_split and split_frames(shards_dir, manifest, val_split, "--val-split") == 0:
        click.echo(
            f"WARNING: {shards_dir}: split {val_split!r} has no frames, so this run is not "
            "validated (pass --val-split '' to skip validation on purpose)",
            err=True,
        )
    try:
        ctx = DistContext.from_env(os.environ)
        config = TrainConfig(
            shards_dir=str(shards_dir),
            out_dir=str(out_dir),
            compile=compile_,
            grad_clip=grad_clip if grad_clip > 0 else None,
            val_split=val_split or None,
            **options,
        )
    except ValueError as err:
        raise click.UsageError(str(err)) from None
    hooks: Any = _ProgressHooks(out_dir, tensorboard) if ctx.is_main else TrainHooks()
    try:
        result = train(config, ctx, hooks)
    except (TrainError, CheckpointError, ManifestError, DataError) as err:
        from mf360.cli import one_line

        raise click.ClickException(one_line(str(err))) from None
    finally:
        if isinstance(hooks, _ProgressHooks):
            hooks.close()
    if ctx.is_main:
        click.echo(
            f"step {result.step}: {result.samples_per_s:.1f} samples/s, {100 * result.data_wait_frac:.1f} % waiting for data"
        )
        click.echo(f"wrote {result.checkpoint} and {out_dir / 'metrics.csv'}")
