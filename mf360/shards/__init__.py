"""Converted shards: writing (`convert/`, `writer`), verified reading (`verified_shard`), streaming
(`dataset`) and random access (`view`), the manifest, its summary (`summary`) and normalisation.

Import the submodules; this file imports none of them (`import mf360.shards` loads neither torch
nor pyarrow).
"""
