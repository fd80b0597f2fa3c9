"""What the tests share: fake and labelled shard datasets, the real-pair tree, fault cases,
process helpers and a toy dataset plugin. Importable as `helpers.*` (pytest's `pythonpath`)."""
