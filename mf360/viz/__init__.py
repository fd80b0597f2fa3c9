"""Pictures of every stage, as RGB uint8 arrays, and the drivers that write them as files.

- `colormap`: `colorize`, a channel to false colours (viridis), empty pixels grey.
- `figures`: pixel-exact panels with titles, azimuth / elevation ticks and colour bars (matplotlib Agg).
- `frames`: single frames of converted shards by split row (`read_frames`, `frame_row`).
- `panels`: channel, camera, overview and reconstruction figures of a frame.
- `recon`: a frame reconstructed with / without camera features, as `mf360 evaluate` scores it (torch).
- `shard_pngs`: `draw_shards`, the PNGs of `mf360 visualize SHARDS_DIR`.
- `overlay`: a scan's points drawn into the fish-eye images (calibration check); `draw_overlays`.
- `curves`: the training curves of `metrics.csv`.
- `points`: panoramas back to coloured point clouds; `point_export`: `export_points`, the .ply.

Submodules import matplotlib, torch and open3d only where they need them.
"""
