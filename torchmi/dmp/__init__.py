"""torchmi.dmp (placeholder until the module lands)."""

__all__: list[str] = []
