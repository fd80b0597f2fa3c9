"""`mf360 train`'s progress output: the tqdm bar, epoch lines, RUN_DIR/steps.csv and TensorBoard."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

# RUN_DIR/steps.csv (`mf360.viz.curves.STEP_LOG_NAME`): epoch is fractional, epochs done +
# batches / batches per epoch.
STEP_COLUMNS = ("step", "epoch", "train_loss", "lr", "samples_per_s")

TENSORBOARD_ABSENT = (
    "note: tensorboard is not installed, so no RUN_DIR/tensorboard logs are written "
    "(pip install tensorboard, or pass --no-tensorboard to silence this note)"
)


class ProgressHooks:
    """tqdm progress bar, per-epoch lines and, when tensorboard is installed, TensorBoard scalars.

    Rank 0 only. `quiet` drops the banner, the bar and the epoch lines. A resumed run with no step
    left sets `nothing_left` (total_steps, start_step) and shows no bar.
    """

    def __init__(self, out_dir: Path, tensorboard: bool, quiet: bool = False) -> None:
        self.out_dir = out_dir
        self.quiet = quiet
        self.bar: Any = None
        self.writer: Any = None
        self.nothing_left: tuple[int, int] | None = None
        self.step_log: Any = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                click.echo(TENSORBOARD_ABSENT, err=True)
            else:
                self.writer = SummaryWriter(str(out_dir / "tensorboard"))

    def on_start(self, info: dict[str, Any]) -> None:
        from tqdm import tqdm

        if info["start_step"] >= info["total_steps"]:
            self.nothing_left = (info["total_steps"], info["start_step"])
            return
        from mf360.viz.curves import STEP_LOG_NAME

        self.step_log = open_step_log(self.out_dir / STEP_LOG_NAME, info["start_step"])
        if not self.quiet:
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
            disable=self.quiet,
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
        if self.step_log is not None:
            epoch = log.epoch + log.batch / log.batches
            self.step_log.write(
                f"{log.step},{epoch:.6g},{log.loss:.6g},{log.lr:.6g},{log.samples_per_s:.4g}\n"
            )
            self.step_log.flush()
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
        if not self.quiet:
            self.bar.write("  ".join(parts))
        if self.writer is not None:
            for key, value in row.items():
                if key not in ("epoch", "step") and isinstance(value, (int, float)):
                    self.writer.add_scalar(f"epoch/{key}", value, row["step"])
            self.writer.flush()

    def on_checkpoint(self, path: Path, step: int) -> None:
        pass

    def close(self) -> None:
        if self.step_log is not None:
            self.step_log.close()
        if self.bar is not None:
            self.bar.close()
        if self.writer is not None:
            self.writer.close()


def open_step_log(path: Path, start_step: int) -> Any:
    """RUN_DIR/steps.csv for appending: a new file, or on resume the rows up to `start_step`.

    Rows past the checkpoint (a killed run logged them, the resumed one trains those steps again)
    are dropped, so the file matches the run as resumed.
    """
    from mf360._io import write_text_atomic

    header = ",".join(STEP_COLUMNS) + "\n"
    kept = [header]
    if start_step > 0 and path.is_file():
        for line in path.read_text(encoding="utf-8").splitlines(keepends=True)[1:]:
            step = line.split(",", 1)[0]
            if step.isdigit() and int(step) <= start_step and line.endswith("\n"):
                kept.append(line)
    write_text_atomic(path, "".join(kept))
    return open(path, "a", encoding="utf-8")
