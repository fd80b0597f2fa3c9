"""A channel registered in a plugin module reaches the conversion workers.

The workers are fresh processes (forkserver / spawn): they know only what they import. The module
that registered a channel is recorded (`mf360.channels.plugin_modules`) and every worker imports
it by name when it starts, so a plugin needs no change to mf360.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

REPO = Path(__file__).resolve().parents[1]

PLUGIN = """
import numpy as np

from mf360.channels import Channel, register_channel


def elevation_deg(pano, point_attrs):
    winners = point_attrs["points"][pano.index[pano.valid], :3].astype(np.float64)
    out = np.zeros(pano.valid.shape, np.float32)
    out[pano.valid] = np.degrees(np.arcsin(winners[:, 2] / np.linalg.norm(winners, axis=1)))
    return out


register_channel(
    Channel("elevation_deg", "deg", "float32", "continuous", "elevation of the point, degrees",
            elevation_deg, 0.0, model_input=False)
)
"""

CONVERT = """
import sys
from pathlib import Path

import toy_elevation_plugin  # registers elevation_deg in this process only
from mf360.channels import plugin_modules
from mf360.shards.convert import ConvertConfig, run_conversion

assert plugin_modules(["elevation_deg", "range_m"]) == ("toy_elevation_plugin",)
run_conversion(ConvertConfig(root=Path(sys.argv[1]), out_dir=Path(sys.argv[2]), workers=2, height=16,
               width=256, cameras=(), channels=("range_m", "index", "elevation_deg")))
"""


def test_a_plugin_channel_is_gathered_by_the_workers(synth_world: Path, tmp_path: Path) -> None:
    from mf360.datasets.scan import read_scan
    from mf360.shards.record import column_to_numpy, read_specs

    (tmp_path / "plugin").mkdir()
    (tmp_path / "plugin" / "toy_elevation_plugin.py").write_text(PLUGIN)
    out = tmp_path / "out"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), str(tmp_path / "plugin")])}
    result = subprocess.run(
        [sys.executable, "-c", CONVERT, str(synth_world), str(out)],
        capture_output=True,
        text=True,
        env=env,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["complete"] and manifest["skipped"] == []
    checked = 0
    for info in manifest["splits"].values():
        for entry in info["shards"]:
            table = pq.read_table(out / entry["file"])
            specs = read_specs(table.schema)
            elevation = column_to_numpy(table["elevation_deg"], specs["elevation_deg"])
            index = column_to_numpy(table["index"], specs["index"])
            for row in range(table.num_rows):
                seq, frame = table["sequence"][row].as_py(), table["frame"][row].as_py()
                scan = read_scan(
                    synth_world
                    / "data_3d_raw"
                    / seq
                    / "velodyne_points"
                    / "data"
                    / f"{frame:010d}.bin"
                )
                valid = index[row] >= 0
                xyz = scan[index[row][valid], :3].astype(np.float64)
                want = np.degrees(np.arcsin(xyz[:, 2] / np.linalg.norm(xyz, axis=1)))
                np.testing.assert_array_equal(elevation[row][valid], want.astype(np.float32))
                assert np.all(elevation[row][~valid] == 0) and valid.sum() > 100
                checked += 1
    assert checked == 8
