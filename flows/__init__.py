"""Prefect flows over the pipeline stages. Only this package imports Prefect."""
