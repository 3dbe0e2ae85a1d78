"""One module per node of the pipeline's DAG; stages never import each other (pyproject.toml's contracts)."""
