"""bevpf_core: the BEV-Patch-PF library (geometry, maps, filter, networks, data, evaluation).

The library has no web, GUI or global state; `app/` builds the console and the CLI on top of it.
Conventions (frames, units, precision) are in the README's "Conventions" section.
"""

__version__ = "0.1.0"
