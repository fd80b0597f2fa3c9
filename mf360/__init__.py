"""mf360: KITTI-360 LiDAR panoramas and fish-eye crops as Parquet shards, and the MaskedFusion360 model."""

__version__ = "0.1.0"
