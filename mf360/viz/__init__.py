"""Pictures of every stage, as RGB uint8 arrays (the CLI writes them as PNG).

- `colormap`: `colorize`, a channel to false colours (viridis), empty pixels grey.
- `figures`: pixel-exact panels with titles, azimuth / elevation ticks and colour bars (matplotlib Agg).
- `frames`: single frames of converted shards by split row (`read_frames`).
- `panels`: channel, camera, overview and reconstruction figures of a frame.
- `recon`: a frame reconstructed with / without camera features, as `mf360 evaluate` scores it (torch).
- `overlay`: a scan's points drawn into the fish-eye images (calibration check).
- `curves`: the training curves of `metrics.csv`.
- `points`: panoramas back to coloured point clouds.

Submodules import matplotlib, torch and open3d only where they need them.
"""
