"""The YAML presets of cavftc (a data package: read them through :func:`cavftc.presets.preset_path`)."""
