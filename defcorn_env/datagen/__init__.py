"""Dataset generation: oriCORN pairs and estimator scenes, sharded and resumable."""
from defcorn_env.datagen.storage import (
    DatasetError, GenerationReport, Manifest, ShardLoader, generate_shards, load_manifest,
    missing_shards, open_dataset, rank_shards, read_shard, shard_path, write_shard,
)

__all__ = [
    "DatasetError", "GenerationReport", "Manifest", "ShardLoader", "generate_shards", "load_manifest",
    "missing_shards", "open_dataset", "rank_shards", "read_shard", "shard_path", "write_shard",
]
