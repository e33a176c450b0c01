"""The console's filter parameters: one validation for every command and route that takes them.

`validate_params(current, changes)` is the only gate: ``PUT /api/params`` and the GUI's sliders
(`SetParams`), and the initial spread of ``POST /api/init`` / the pose tool (`Initialise`) all go
through it, so a value one route refuses no other accepts. It validates against
`bevpf_core.config.schema.FilterConfig` (types, ranges, every number finite), then what only the
console limits: at most `MAX_PARTICLES` particles, and τ_α / γ for which the attenuation does not
overflow.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from pydantic import ValidationError

from app.console.commands import InvalidCommand
from app.console.user_text import printable
from bevpf_core.config.schema import FilterConfig

MAX_PARTICLES = 65_536
"""Largest particle count `SetParams` accepts (the filter and its scoring scale linearly with it)."""


def validate_params(current: FilterConfig, changes: Mapping[str, Any]) -> FilterConfig:
    """The parameters `current` with `changes` applied, if they are valid together.

    Raises:
        InvalidCommand: an unknown key, a value of the wrong type, out of range or not finite, too many
            particles, or an attenuation that overflows (the message names the parameter).
    """
    try:
        params = FilterConfig.model_validate({**current.model_dump(), **dict(changes)})
    except ValidationError as err:
        raise InvalidCommand(format_validation(err)) from None
    except TypeError as err:  # keys that are not strings
        raise InvalidCommand(f"parameters must map names to values: {printable(str(err))}") from None
    if params.num_particles > MAX_PARTICLES:
        raise InvalidCommand(f"parameter 'num_particles': at most {MAX_PARTICLES} in the console, "
                             f"got {params.num_particles}")
    check_attenuation(params)
    return params


def format_validation(err: ValidationError) -> str:
    """Pydantic's errors as one sentence naming each parameter (user text made printable, bounded)."""
    parts = []
    for e in err.errors():
        key = printable(".".join(str(p) for p in e["loc"]), 80)
        if e["type"] == "extra_forbidden":
            parts.append(f"unknown parameter '{key}' (known: {', '.join(FilterConfig.model_fields)})")
        else:
            parts.append(f"parameter '{key}': {e['msg']} (got {printable(repr(e.get('input')), 80)})")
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
