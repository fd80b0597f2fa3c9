"""tools/pretraining_seeds.py: the helpers that let its comparisons share the scratch runs."""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tools"))

from pretraining_seeds import _link_scratch_runs, _merge, _trained


def test_only_the_scratch_inits_runs_are_linked_and_nothing_is_overwritten(tmp_path: Path) -> None:
    src, dst = tmp_path / "cmp-scratch", tmp_path / "cmp-s1"
    for init in ("scratch", "scratch-lidar-arch", "mf360"):  # as runs/ names the inits
        run = src / "runs" / "finetune" / "0.1" / init / "seed0-lr0.01"
        run.mkdir(parents=True)
        (run / "finetune.pt").write_bytes(init.encode())
        (run.parent / "seed0-lr0.01.json").write_text(init)
    kept = dst / "runs" / "finetune" / "0.1" / "scratch" / "seed0-lr0.01.json"
    kept.parent.mkdir(parents=True)
    kept.write_text("mine")
    assert _link_scratch_runs(src, dst) == 3  # 2 files of scratch-LiDAR-arch, 1 of scratch
    assert kept.read_text() == "mine"
    linked = dst / "runs" / "finetune" / "0.1" / "scratch-lidar-arch" / "seed0-lr0.01.json"
    assert linked.stat().st_ino == (src / linked.relative_to(dst)).stat().st_ino  # a hard link
    assert not (dst / "runs" / "finetune" / "0.1" / "mf360").exists()
    assert _link_scratch_runs(src, dst) == 0  # a rerun links nothing twice


def test_a_training_is_finished_when_metrics_hold_every_epoch(tmp_path: Path) -> None:
    assert not _trained(tmp_path, 2)
    (tmp_path / "metrics.csv").write_text("epoch,loss\n0,1.0\n")
    assert not _trained(tmp_path, 2)
    (tmp_path / "metrics.csv").write_text("epoch,loss\n0,1.0\n1,0.9\n")
    assert _trained(tmp_path, 2)


def test_merge_keeps_every_protocol(tmp_path: Path) -> None:
    for protocol in ("finetune", "linear"):
        (tmp_path / protocol).mkdir()
        report = {"meta": {"seeds": [0]}, "results": {protocol: {"0.1": {}}},
                  "lr_selection": {protocol: {"0.1": {}}}}  # fmt: skip
        (tmp_path / protocol / "finetune_compare.json").write_text(json.dumps(report))
    merged = json.loads(
        _merge([tmp_path / "finetune", tmp_path / "linear"], tmp_path / "m.json").read_text()
    )
    assert list(merged["results"]) == list(merged["lr_selection"]) == ["finetune", "linear"]
    assert merged["meta"]["merged_from"] == [str(tmp_path / "finetune"), str(tmp_path / "linear")]
