"""The models: plain torch.nn.Modules, one file each (docs/models.md). This package never imports bench."""


class SettingError(ValueError):
    """A model's argument that cannot work, raised when the model is constructed (or a mode is asked
    for); the message starts with `name=value` and says the fix ("num_gu=0 is invalid: use 1 or more
    generative units per layer"). The harness answers exactly this type with one line naming the
    config key (model.num_gu=0 ...) and exit code 2 (bench.config.components.build); any other exception a model
    raises is a bug and keeps its traceback. data.SettingError is the worlds' twin: models and
    worlds never import each other."""
