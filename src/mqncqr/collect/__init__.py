"""D4RL-style datasets for Gymnasium v5 made with the project's own online SAC
(docs/algorithm.md#making-d4rl-style-datasets)."""
