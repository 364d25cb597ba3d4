"""The project's error kinds (see DESIGN.md, "Errors, three kinds")."""


class ConfigError(ValueError):
    """Bad configuration or arguments: one clear line naming the field and the fix; the CLI exits 2."""
