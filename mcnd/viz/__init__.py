"""Live views of a run (Rerun); optional: `pip install mcnd[viewer]`."""
