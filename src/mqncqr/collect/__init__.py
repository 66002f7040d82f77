"""D4RL-style datasets for Gymnasium v5 made with the project's own online SAC (SPEC 4.3)."""
