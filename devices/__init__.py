"""Device families: codec (pure), driver (transport), twin (simulated device)."""
