"""Reading what the stages wrote: manifests, token stores, frames and images, token windows, clips, the xarray API."""
