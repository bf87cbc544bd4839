"""Ray sampling and SDF volume rendering."""
