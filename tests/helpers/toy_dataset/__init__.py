"""A made-up dataset for the recipe "add a dataset" (docs/architecture.md): this folder plus one
registry line, `SourceSpec.of_module("toy", "helpers.toy_dataset.source", ...)`."""
