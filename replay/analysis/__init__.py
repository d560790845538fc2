"""Signal analyses on recorded data (no I/O)."""
