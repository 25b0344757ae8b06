"""The one error type the harness answers with a single line and a non-zero exit."""


class ConfigError(ValueError):
    """A setting that cannot work; the message names the key and the fix."""

    @classmethod
    def from_component(cls, group: str, error: Exception) -> "ConfigError":
        """Prefix a model's or world's own message ("num_gu=0 is invalid: ...") with its group."""
        cause = error.__cause__ or error  # hydra.utils.instantiate wraps the component's error
        return cls(f"{group}.{cause}")
