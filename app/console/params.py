"""The console's filter parameters: validation shared by every command and route that takes them.
"""

from __future__ import annotations

from pydantic import ValidationError

from app.console.commands import (
    InvalidCommand,
)
from bevpf_core.config.schema import FilterConfig


def format_validation(err: ValidationError) -> str:
    parts = []
    for e in err.errors():
        key = ".".join(str(p) for p in e["loc"])
        if e["type"] == "extra_forbidden":
            parts.append(f"unknown parameter '{key}' (known: {', '.join(FilterConfig.model_fields)})")
        else:
            parts.append(f"parameter '{key}': {e['msg']} (got {e.get('input')!r})")
    return "; ".join(parts)


def check_attenuation(params: FilterConfig) -> None:
    """Refuse τ_α and γ for which α = 1 / (1 + (σ²/τ_α)^γ) overflows at plausible σ² (1e-6 … 1e6)."""
    from bevpf_core.filter.observation import attenuation

    for sigma2 in (1e-6, 1.0, params.sigma_ema_init, 1e6):
        try:
            attenuation(sigma2, params.tau_alpha, params.gamma)
        except ArithmeticError:
            raise InvalidCommand(
                f"parameters 'tau_alpha' = {params.tau_alpha!r} and 'gamma' = {params.gamma!r}: the attenuation "
                f"1 / (1 + (sigma2/tau_alpha)^gamma) overflows at sigma2 = {sigma2:g}"
            ) from None


MAX_PARTICLES = 65_536
"""Largest particle count `SetParams` accepts (the filter and its scoring scale linearly with it)."""
