"""The infrastructure every stage shares: errors, settings and tags, artefacts and the stage record,
the folder layout, executors, logs, plots and media, seeds, checkpoints and devices.

The bottom of the library: it imports nothing of `worldmodels` above it (only `envs`, for game
names and the games' errors).
"""
