"""Dataset adapters: turn a dataset on disk into manifest records. One module per dataset."""

from pipeline.adapters.base import AdapterResult, DatasetAdapter, SkipRecord, get_adapter, register_adapter

__all__ = ["AdapterResult", "DatasetAdapter", "SkipRecord", "get_adapter", "register_adapter"]
