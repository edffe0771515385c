"""Ready-made experiments for ``classroom run --preset NAME``; each is a TOML file to copy."""
