"""Tools that build or extend the object library (e.g. `python -m dataset_tools.import_mesh`)."""
