"""Compile the subset of JSON Schema that vsfl's reply schemas use into a GBNF grammar.

llama.cpp servers take a grammar in GBNF (``"grammar": "..."`` in the request). Compared with
llama-cpp-python's own schema converter, this one honours integer ``minimum``/``maximum``
(so coordinates can only be 0..600) and writes compact JSON (no optional whitespace), which
makes replies shorter and grammar-constrained sampling cheaper.

Supported: ``object`` (every property required, emitted in the schema's order, no extra
properties), ``array`` with ``prefixItems`` (fixed length) or ``items`` with
``minItems``/``maxItems``, ``integer`` with optional non-negative ``minimum``/``maximum``,
``string`` with optional ``maxLength`` (no escapes, no control characters), ``enum`` of integers
or strings. Anything else raises `ValueError`.
"""

from __future__ import annotations

import json
import re
from typing import Any


def _digits_range(low: str, high: str) -> str:
    """A GBNF expression for the fixed-width digit strings from `low` to `high` (same width)."""
    if len(low) == 1:
        return f"[{low}-{high}]" if low != high else f'"{low}"'
    if low[0] == high[0]:
        return f'"{low[0]}" ' + _digits_range(low[1:], high[1:])
    width = len(low) - 1
    parts = [f'"{low[0]}" ' + _digits_range(low[1:], "9" * width)]
    first, last = int(low[0]), int(high[0])
    if last - first > 1:
        parts.append(f"[{first + 1}-{last - 1}]" + " [0-9]" * width)
    parts.append(f'"{high[0]}" ' + _digits_range("0" * width, high[1:]))
    return "(" + " | ".join(parts) + ")"


def integer_range(minimum: int, maximum: int) -> str:
    """A GBNF expression matching the decimal integers in [minimum, maximum] (no leading
    zeros), 0 <= minimum <= maximum."""
    if minimum < 0 or maximum < minimum:
        raise ValueError(f"unsupported integer range [{minimum}, {maximum}]")
    parts = []
    for width in range(len(str(minimum)), len(str(maximum)) + 1):
        low = max(minimum, 10 ** (width - 1) if width > 1 else 0)
        high = min(maximum, 10**width - 1)
        if low <= high:
            parts.append(_digits_range(str(low), str(high)))
    return parts[0] if len(parts) == 1 else "(" + " | ".join(parts) + ")"


def _literal(text: str) -> str:
    return json.dumps(text)  # a GBNF string literal uses the same escapes as JSON


class _Compiler:
    def __init__(self) -> None:
        self.rules: dict[str, str] = {}

    def rule(self, name: str, body: str) -> str:
        """The name of a rule with `body`: an existing one with the same body, else a new rule
        (GBNF names allow only letters, digits and '-')."""
        for existing, existing_body in self.rules.items():
            if existing_body == body and existing != "root":
                return existing
        name = re.sub(r"[^A-Za-z0-9-]+", "-", name).strip("-") or "r"
        if name in self.rules:
            index = 2
            while f"{name}-{index}" in self.rules:
                index += 1
            name = f"{name}-{index}"
        self.rules[name] = body
        return name

    def visit(self, schema: Any, name: str) -> str:
        if not isinstance(schema, dict):
            raise ValueError(f"{name}: unsupported schema {schema!r}")  # noqa: TRY004 -- callers catch ValueError
        if "enum" in schema:
            return "(" + " | ".join(_literal(json.dumps(value)) for value in schema["enum"]) + ")"
        kind = schema.get("type")
        if kind == "object":
            properties = schema.get("properties", {})
            missing = set(properties) - set(schema.get("required", []))
            if missing:
                raise ValueError(f"{name}: optional properties are not supported ({sorted(missing)})")
            parts = []
            for index, (key, sub) in enumerate(properties.items()):
                prefix = "," if index else ""
                parts.append(_literal(f'{prefix}"{key}":') + " " + self.visit(sub, f"{name}-{key}"))
            body = '"{" ' + " ".join(parts) + ' "}"' if parts else '"{}"'
            return self.rule(name, body)
        if kind == "array":
            if "prefixItems" in schema:
                items = [self.visit(sub, f"{name}-{i}") for i, sub in enumerate(schema["prefixItems"])]
                return self.rule(name, '"[" ' + ' "," '.join(items) + ' "]"')
            item = self.visit(schema["items"], f"{name}-item")
            low, high = int(schema.get("minItems", 0)), schema.get("maxItems")
            if high is None:
                tail = f'("," {item})*'
            else:
                tail = f'("," {item}){{0,{int(high) - 1}}}' if int(high) > 1 else ""
            if low == 0:
                body = f'"[" ({item} {tail})? "]"'
            else:
                head = " ".join([item] + [f'"," {item}'] * (low - 1))
                rest = ""
                if high is None:
                    rest = f'("," {item})*'
                elif int(high) > low:
                    rest = f'("," {item}){{0,{int(high) - low}}}'
                body = f'"[" {head} {rest} "]"'
            return self.rule(name, body)
        if kind == "integer":
            if "minimum" in schema and "maximum" in schema:
                return self.rule(name, integer_range(int(schema["minimum"]), int(schema["maximum"])))
            return self.rule(name, '"-"? ("0" | [1-9] [0-9]{0,15})')
        if kind == "string":
            high = schema.get("maxLength")
            low = int(schema.get("minLength", 0))
            repeat = f"{{{low},{int(high)}}}" if high is not None else ("*" if low == 0 else f"{{{low},}}")
            return self.rule(name, '"\\"" [^"\\\\\\x00-\\x1f]' + repeat + ' "\\""')
        raise ValueError(f"{name}: unsupported schema type {kind!r}")


def schema_to_gbnf(schema: dict[str, Any]) -> str:
    """The GBNF grammar (``root ::= ...`` first) of compact JSON matching `schema`."""
    compiler = _Compiler()
    root = compiler.visit(schema, "root")
    if root != "root":
        compiler.rules = {"root": root, **compiler.rules}
    lines = [f"root ::= {compiler.rules.pop('root')}"]
    lines += [f"{name} ::= {body}" for name, body in compiler.rules.items()]
    return "\n".join(lines) + "\n"
