"""The street-split protocol's bookkeeping: combining evaluations over training seeds."""

from __future__ import annotations

import statistics
from pathlib import Path

import pytest

from mf360.train.experiment import (
    ExperimentError,
    ExperimentPlan,
    Variant,
    ablation_table,
    combine_reports,
    goal_check,
    result_table,
    run_parallel,
)

M = "range_mae_masked_m"


def fake_report(camera: float, lidar: float, interp: float, shuffled: float) -> dict:
    """An `mf360 evaluate` eval.json with one split and the inputs the experiment reads."""
    values = {
        "camera": camera,
        "camera_shuffled": shuffled,
        "lidar_only": lidar,
        "interp_baseline": interp,
    }
    return {
        "mask_seeds": [0, 1, 2],
        "results": {"test": {k: {M: v, "ms_ssim_masked": 0.5} for k, v in values.items()}},
        "std": {"test": {k: {M: 0.01, "ms_ssim_masked": 0.0} for k in values}},
    }


def test_combine_reports_means_stds_and_per_seed_order() -> None:
    cams, lids = [1.0, 1.2, 1.1], [1.5, 1.4, 1.6]
    reports = [fake_report(c, li, 2.0, 3.0) for c, li in zip(cams, lids, strict=True)]
    out = combine_reports(reports, [4, 5, 6])
    assert out["training_seeds"] == [4, 5, 6] and out["mask_seeds"] == [0, 1, 2]
    assert out["per_training_seed"]["test"]["camera"][M] == cams
    assert out["results"]["test"]["camera"][M] == pytest.approx(statistics.mean(cams))
    assert out["std"]["test"]["lidar_only"][M] == pytest.approx(statistics.stdev(lids))
    assert out["mask_seed_std"]["test"]["camera"][M] == pytest.approx(0.01)
    (head,) = out["headline"]
    diffs = [c - li for c, li in zip(cams, lids, strict=True)]
    assert head["input"] == "camera" and head["other"] == "lidar_only"
    assert head["diff_mean"] == pytest.approx(statistics.mean(diffs))
    assert head["diff_std"] == pytest.approx(statistics.stdev(diffs))
    assert head["ratio"] == pytest.approx(statistics.mean(cams) / statistics.mean(lids))
    assert head["beyond_2_std"] == (abs(statistics.mean(diffs)) > 2 * statistics.stdev(diffs))
    assert [r["other"] for r in out["reliance"]] == ["camera_shuffled"]
    with pytest.raises(ValueError, match="3 training seeds"):
        combine_reports(reports[:2], [4, 5, 6])


def test_goal_check_needs_every_condition_and_three_seeds() -> None:
    # A gap of 0.5 m with a spread of 0.01: beyond 2 std, 0.67 x LiDAR-only, both below interp.
    good = combine_reports([fake_report(c, 1.5, 2.0, 3.0) for c in (0.99, 1.0, 1.01)], [0, 1, 2])
    assert all(goal_check(good).values())
    close = combine_reports([fake_report(c, 1.05, 2.0, 3.0) for c in (0.9, 1.0, 1.1)], [0, 1, 2])
    checks = goal_check(close)
    assert not checks["fusion <= 0.9 x LiDAR-only"] and not checks["gap > 2 std"]
    above = combine_reports([fake_report(2.1, 2.5, 2.0, 3.0) for _ in range(3)], [0, 1, 2])
    assert not goal_check(above)["fusion below interp"]
    one = combine_reports([fake_report(1.0, 1.5, 2.0, 3.0)], [0])
    assert not goal_check(one)["gap > 2 std"] and not goal_check(one)["3+ training seeds"]
    assert not one["headline"][0]["beyond_2_std"]  # no spread over one seed
    text = result_table(good)
    assert "| camera |" in text and "reliance" in text and "goal on test" in text
    assert "`v`" in ablation_table({"v": good}, {"v": "note"})


def test_plan_splits_by_street_and_refuses_overlaps(tmp_path: Path) -> None:
    plan = ExperimentPlan()
    args = plan.convert_args(tmp_path / "w", tmp_path / "s", 1)
    assert args[args.index("--split") + 1] == "sequences"
    assert len(plan.test_streets) >= 3
    assert args[args.index("--test") + 1] == "8,9,10,18"
    run = plan.train_args(tmp_path / "s", tmp_path / "r", "none", 7, Variant("v", ("--loss", "l1")))
    assert run[run.index("--seed") + 1] == "7" and run[-2:] == ["--loss", "l1"]
    with pytest.raises(ValueError, match="disjoint"):
        ExperimentPlan(val_streets=(0, 6))


def test_parallel_trainings_write_the_bytes_of_one_in_process_run(tmp_path: Path) -> None:
    """`jobs` > 1 only changes when a run happens: two `mf360 train` processes side by side end
    with the weights of the same command run in this process, and each writes its own log."""
    import torch
    from click.testing import CliRunner
    from helpers.fakeshards import make_dataset

    from mf360.cli import main

    make_dataset(
        tmp_path / "data", {"train": 8, "val": 2}, height=16, width=64, camera_size=(16, 64)
    )
    plan = ExperimentPlan(preset="tiny", epochs=1, max_steps=3, batch_size=2, jobs=2)
    args = {
        # No validation: MS-SSIM needs taller panoramas than this tiny dataset's.
        name: plan.train_args(
            tmp_path / "data", tmp_path / name, fusion, 5, Variant("v", ("--val-split", ""))
        )
        for name, fusion in (("token", "token"), ("none", "none"))
    }
    assert args["token"][-2:] == ["--threads", "1"]  # 1 thread per job unless asked otherwise
    jobs = [(name, a, tmp_path / f"{name}.log") for name, a in args.items()]
    seconds = run_parallel(jobs, 2)
    assert len(seconds) == 2 and all(s > 0 for s in seconds)
    assert all((tmp_path / f"{name}.log").stat().st_size > 0 for name in args)
    reference = [*args["token"][:3], str(tmp_path / "ref"), *args["token"][4:]]
    threads = torch.get_num_threads()
    try:
        result = CliRunner().invoke(main, reference)
    finally:
        torch.set_num_threads(threads)
    assert result.exit_code == 0, result.output

    def weights(run: Path) -> dict:
        return torch.load(run / "checkpoint.pt", weights_only=False)["model"]

    a, b = weights(tmp_path / "token"), weights(tmp_path / "ref")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_a_failed_parallel_job_is_one_error_naming_its_log(tmp_path: Path) -> None:
    jobs = [("fine", ["inspect", "--help"], tmp_path / "a.log"),
            ("broken", ["inspect", str(tmp_path / "missing")], tmp_path / "b.log")]  # fmt: skip
    with pytest.raises(
        ExperimentError, match=r"`mf360 inspect` failed \(exit [12]\): broken; log .*b\.log"
    ):
        run_parallel(jobs, 2)
    assert "Usage" in (tmp_path / "a.log").read_text()  # the other job still ran


def test_a_job_after_a_failed_one_never_runs_and_the_others_do(tmp_path: Path) -> None:
    jobs = [("broken", ["inspect", str(tmp_path / "missing")], tmp_path / "a.log"),
            ("needs broken", ["inspect", "--help"], tmp_path / "b.log"),
            ("free", ["inspect", "--help"], tmp_path / "c.log"),
            ("needs free", ["inspect", "--help"], tmp_path / "d.log")]  # fmt: skip
    with pytest.raises(ExperimentError, match="broken; log"):
        run_parallel(jobs, 2, after=[[], [0], [], [2]])
    assert not (tmp_path / "b.log").exists()
    assert (tmp_path / "d.log").stat().st_mtime >= (tmp_path / "c.log").stat().st_mtime
    assert "Usage" in (tmp_path / "d.log").read_text()


def test_a_variant_option_replaces_the_plans_so_each_option_is_printed_once(tmp_path: Path) -> None:
    plan = ExperimentPlan(train_extra=("--fusion-locality", "1.0", "--val-max-batches", "2"))
    args = plan.train_args(tmp_path, tmp_path / "r", "token", 0, Variant("v", ("--mask-ratio", "0.75", "--val-max-batches", "3")))  # fmt: skip
    names = [a for a in args if a.startswith("--")]
    assert len(names) == len(set(names)), args
    assert args[args.index("--mask-ratio") + 1] == "0.75"
    assert args[args.index("--val-max-batches") + 1] == "3"
    assert args[args.index("--fusion-locality") + 1] == "1.0"  # the plan's other options stay
    plain = plan.train_args(tmp_path, tmp_path / "r", "none", 0, Variant("p"))
    assert plain[plain.index("--mask-ratio") + 1] == "0.5"
