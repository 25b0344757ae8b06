"""The worlds: datamodules that generate their data (docs/worlds.md). This package never imports bench."""


class SettingError(ValueError):
    """A world's argument that cannot work, raised when it is constructed or when its data are
    generated (`setup`: checks that need the data); the message starts with `name=value` and says
    the fix ("seq_len=1 is too short: ..."). The harness answers exactly this type with one line
    naming the config key (data.seq_len=1 ...) and exit code 2 (bench.config.components.build, bench.run.app.prepare);
    any other exception a world raises is a bug and keeps its traceback. models.SettingError is the
    models' twin: models and worlds never import each other."""
