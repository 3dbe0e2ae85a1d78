"""Dataset adapters: turn a dataset on disk into manifest records. One module per dataset; the list of them
all is ``registry.ADAPTERS``."""
