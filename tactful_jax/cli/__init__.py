"""Command-line interface (`tactful ...`): the only layer that reads flags, files and environment."""
