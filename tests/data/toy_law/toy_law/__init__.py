"""A toy tray control law for maglev-bench (docs/control-laws.md)."""
