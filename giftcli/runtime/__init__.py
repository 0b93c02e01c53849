"""How gift runs: devices, CPU defaults, memory guard, atomic outputs, locks, progress, errors."""
