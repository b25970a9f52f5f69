"""One-line config checks shared by the chunked and hierarchical methods (called from `check_config`)."""

from hiqc.errors import fail


def require_positive(config: dict, *keys: str) -> None:
    for key in keys:
        if config[key] < 1:
            fail(f"config key {key!r} must be >= 1, got {config[key]}")


def require_fraction(config: dict, *keys: str) -> None:
    """Expectiles and quantiles: strictly inside (0, 1)."""
    for key in keys:
        if not 0.0 < config[key] < 1.0:
            fail(f"config key {key!r} must be in (0, 1), got {config[key]}")


def require_at_most(config: dict, small: str, large: str, why: str) -> None:
    if config[small] > config[large]:
        fail(f"config key {small!r} ({config[small]}) must be <= {large!r} ({config[large]}): {why}")
