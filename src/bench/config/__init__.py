"""A job's config: where conf/ is, the Trainer's arguments, presets on the command line, the
components built from it and their checks, and what identifies a configuration."""
