"""Tools that build or extend the object library and the grasp dataset
(`python -m dataset_tools.import_mesh`, `python -m dataset_tools.build`)."""
