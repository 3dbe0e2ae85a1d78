"""Pure compute for fr3d: geometry, the synthetic world, models, metrics. No I/O layout, no Prefect."""
