"""What `mf360 synth` generates: `SynthConfig`, validated, and its error type."""

from __future__ import annotations

from dataclasses import dataclass

from mf360.datasets.kitti360.layout import TEST_SEQUENCES, TRAIN_SEQUENCES
from mf360.synthetic import rig

TRAIN_NUMBERS = tuple(int(s.split("_")[4]) for s in TRAIN_SEQUENCES)
TEST_NUMBERS = tuple(int(s.split("_")[4]) for s in TEST_SEQUENCES)
MIN_IMAGE_SIZE = 32
LAYOUTS = ("kitti360", "semantickitti")


class SynthError(ValueError):
    """A synthetic world cannot be written as asked (bad configuration, occupied root)."""


@dataclass(frozen=True)
class SynthConfig:
    """What to generate.

    Attributes:
        sequences: number of sequences (at most 9 training + 2 test ones, as in KITTI-360).
        frames: frames per sequence (ids 0 .. frames - 1).
        image_size: side of the square fish-eye images in pixels (1400 = native; smaller scales the
            intrinsics).
        seed: the world's seed.
        test_sequences: how many of the sequences are KITTI-360 test sequences (0008, 0018); None:
            one when `sequences >= 2`, else none.
        debug: also write per-point / per-pixel surface ids and depth under ROOT/debug/.
        perspective: also render the forward perspective cameras image_00 / image_01
            (rectified pinholes, `mf360.synthetic.perspective`).
        workers: processes rendering frames; 0 = one per CPU core.
        layout: the folder tree written: "kitti360" (the KITTI-360 layout with mf360's label
            extension) or "semantickitti" (`sequences/NN/...`, see `mf360.synthetic.layouts`).
    """

    sequences: int = 2
    frames: int = 40
    image_size: int = rig.NATIVE_IMAGE_SIZE
    seed: int = 0
    test_sequences: int | None = None
    debug: bool = False
    workers: int = 0
    perspective: bool = False
    layout: str = "kitti360"

    def n_test(self) -> int:
        """The number of test sequences."""
        if self.test_sequences is None:
            return 1 if self.sequences >= 2 else 0
        return self.test_sequences

    def sequence_numbers(self) -> tuple[int, ...]:
        """KITTI-360 sequence numbers: training ones in order (0, 2, 3, ...), then test ones (8, 18)."""
        self.validate()
        n_test = self.n_test()
        return tuple(sorted(TRAIN_NUMBERS[: self.sequences - n_test] + TEST_NUMBERS[:n_test]))

    def validate(self) -> None:
        """Raise SynthError naming the bad option."""
        if self.sequences < 1:
            raise SynthError(f"--num-sequences must be >= 1, got {self.sequences}")
        n_test = self.n_test()
        if not 0 <= n_test <= len(TEST_NUMBERS):
            raise SynthError(f"--test-sequences must be 0..{len(TEST_NUMBERS)}, got {n_test}")
        if n_test > self.sequences:
            raise SynthError(
                f"--test-sequences ({n_test}) cannot exceed --num-sequences ({self.sequences})"
            )
        if self.sequences - n_test > len(TRAIN_NUMBERS):
            raise SynthError(
                f"KITTI-360 has {len(TRAIN_NUMBERS)} training sequences; {self.sequences} "
                f"sequences with {n_test} test ones need {self.sequences - n_test} "
                "(use more --frames for a larger world)"
            )
        if self.frames < 1:
            raise SynthError(f"--frames must be >= 1, got {self.frames}")
        if not MIN_IMAGE_SIZE <= self.image_size <= rig.NATIVE_IMAGE_SIZE:
            raise SynthError(
                f"--image-size must be {MIN_IMAGE_SIZE}..{rig.NATIVE_IMAGE_SIZE}, got {self.image_size}"
            )
        if self.workers < 0:
            raise SynthError(f"--workers must be >= 0, got {self.workers}")
        if self.layout not in LAYOUTS:
            raise SynthError(f"--layout must be one of {', '.join(LAYOUTS)}, got {self.layout!r}")
        if self.debug and self.layout != "kitti360":
            raise SynthError("--debug writes the KITTI-360 layout's debug files; drop --layout")
