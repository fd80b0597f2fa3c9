"""The `mf360` command line.

Each sub-command lives in its own module under `mf360/cli/` and is imported only when it runs,
so `mf360 --help` stays fast (no torch, no open3d at start-up). To add a command, write
`mf360/cli/<name>.py` with a click command called `command` and list it in `COMMANDS`.
"""

from __future__ import annotations

import difflib
import errno
import importlib

import click

from mf360 import __version__

# name -> (module under mf360.cli, one-line help shown by `mf360 --help`)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": (
        "demo",
        "The whole experiment on a synthetic world: synth, convert, train, evaluate, visualize.",
    ),
    "synth": ("synth", "Write a small synthetic KITTI-360 world (exact on-disk layout)."),
    "project": ("project", "Project one LiDAR scan to range / intensity / height panoramas."),
    "convert": ("convert", "Convert a KITTI-360 root into Parquet shards (parallel, resumable)."),
    "inspect": ("inspect", "Summarise a converted dataset from its manifest."),
    "merge": ("merge", "Join datasets converted in sequence partitions."),
    "train": ("train", "Train MaskedFusion360 on converted shards (torchrun for several GPUs)."),
    "evaluate": ("evaluate", "Masked metrics: camera, controls, LiDAR-only, baselines."),
    "finetune": (
        "finetune",
        "Fine-tune a LiDAR segmentation network from a checkpoint's encoder or from scratch.",
    ),
    "finetune-compare": (
        "finetune_compare",
        "What pre-training is worth: linear probe and fine-tuning over label fractions and seeds.",
    ),
    "evaluate-seg": (
        "evaluate_seg",
        "Segmentation scores: per-class IoU and mIoU (pixels and points), confusion, panels.",
    ),
    "visualize": (
        "visualize",
        "PNG panoramas, reconstructions, calibration overlays and training curves.",
    ),
    "export-points": (
        "export_points",
        "Write a panorama (original or reconstructed) as a coloured .ply point cloud.",
    ),
}


class LazyGroup(click.Group):
    """A click group that imports a sub-command's module only when that command is used."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return list(COMMANDS)

    def resolve_command(
        self, ctx: click.Context, args: list[str]
    ) -> tuple[str | None, click.Command | None, list[str]]:
        name = args[0] if args else ""
        if args and name not in COMMANDS and not name.startswith("-"):
            hint = did_you_mean(name, COMMANDS)
            ctx.fail(f"No such command {name!r}.{hint}")
        return super().resolve_command(ctx, args)

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        if cmd_name not in COMMANDS:
            return None
        module = importlib.import_module(f"mf360.cli.{COMMANDS[cmd_name][0]}")
        return module.command

    def invoke(self, ctx: click.Context) -> object:
        # User and environment errors end in one line, never a traceback: the OS's (permissions,
        # disk full, missing files) and mf360's own error types (bad data, checkpoints, options).
        try:
            return super().invoke(ctx)
        except OSError as err:
            raise click.ClickException(os_error_message(err)) from None
        except (ValueError, RuntimeError) as err:
            if type(err).__module__.startswith("mf360."):
                raise click.ClickException(one_line(str(err))) from None
            raise

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        # Short help from the registry, so listing commands imports none of them.
        rows = [(name, help_text) for name, (_, help_text) in COMMANDS.items()]
        with formatter.section("Commands"):
            formatter.write_dl(rows)


EXIT_CODES = """\b
Exit codes: 0 done; 1 runtime error (bad data, a failed run, the OS); 2 usage error (an
unknown command, option, choice, split or sequence; a device this machine lacks).
Every error is one line on stderr, without a traceback. Commands are described in docs/cli.md."""


@click.group(
    cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]}, epilog=EXIT_CODES
)
@click.version_option(__version__, prog_name="mf360")
def main() -> None:
    """mf360: KITTI-360 -> LiDAR panoramas + fish-eye crops -> Parquet shards -> MaskedFusion360.

    \b
    Typical run:
      mf360 synth --out world/           # or use a real KITTI-360 root
      mf360 convert world/ --out shards/
      mf360 train shards/ --out run/
      mf360 evaluate run/checkpoint.pt shards/
      mf360 visualize shards/ --out png/
    """


def did_you_mean(name: str, known: object) -> str:
    """ " Did you mean 'x'?" for the closest of `known` (an iterable of str), or "" when none is close."""
    matches = difflib.get_close_matches(name, list(known), n=1)  # type: ignore[call-overload]
    return f" Did you mean {matches[0]!r}?" if matches else ""


def os_error_message(err: OSError) -> str:
    """One line for an OSError: the file, what the OS said, and for a full disk what to do."""
    where = f"{err.filename}: " if err.filename else ""
    text = f"{where}{err.strerror or err}"
    if err.errno == errno.ENOSPC:
        text += " (free some space and run the same command again; no partial file was kept)"
    elif err.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        text += " (check the permissions of that path)"
    return text


def one_line(text: str) -> str:
    """An error message without the traceback a DataLoader worker's error carries.

    ("Caught DataError in DataLoader worker process 0. Original Traceback ...": its last line.)
    """
    if "Original Traceback" not in text:
        return text
    last = text.strip().splitlines()[-1]
    head, sep, rest = last.partition(": ")
    return rest if sep and "." in head and " " not in head else last
