"""Grasp-data synthesis for Multi-GraspSet-style datasets (issue 5).

- `optimizer`: DexGraspNet-style energy optimisation for dexterous hands (Allegro, Shadow).
- `gripper`: antipodal sampling for the Panda gripper.
- `filter`: physics filter (every candidate goes through `env.step`).
- `annotate`, `conversations`, `phrasings`: contact text and LLaVA-style conversations.
- `dataset`: Parquet / JSONL files and a typed loader. CLI: `python -m dataset_tools.build`.
"""
