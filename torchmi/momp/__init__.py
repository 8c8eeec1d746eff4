"""torchmi.momp (placeholder until the module lands)."""

__all__: list[str] = []
