"""The primitives of a jaxpr, nested ones included (cond branches, scans, pjit bodies)."""

from __future__ import annotations


def primitives(jaxpr):
    """Yield (primitive name, params) of every equation of `jaxpr` and of every jaxpr in their
    parameters, depth first."""
    for eqn in jaxpr.eqns:
        yield eqn.primitive.name, eqn.params
        for value in eqn.params.values():
            for sub in value if isinstance(value, (list, tuple)) else [value]:
                if hasattr(sub, "eqns"):
                    yield from primitives(sub)
                elif hasattr(sub, "jaxpr"):
                    inner = sub.jaxpr
                    yield from primitives(inner if hasattr(inner, "eqns") else inner.jaxpr)


def ffi_targets(closed_jaxpr) -> set[str]:
    """The FFI targets (custom calls: vsfl's native kernels) a traced program calls."""
    return {str(params.get("target_name")) for name, params in primitives(closed_jaxpr.jaxpr) if name == "ffi_call"}
