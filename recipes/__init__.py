"""Recipes: one script per task, each an importable ``main(cfg)`` with a dataclass config."""
