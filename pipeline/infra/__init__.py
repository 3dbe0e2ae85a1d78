"""Infrastructure every layer may use: atomic writes, locks, fault points, interrupts, devices, the machine, paths."""
