"""MkDocs hook: the reference pages (CLI, settings, job kinds, REST API) generated from the code at build time.

A page under `docs/reference/` holds a short hand-written introduction and a marker line
`<!-- vmc-reference: NAME -->`; this hook replaces the marker with markdown built from the code, so a flag, a
setting, a config field or a route is described in one place: where it is defined.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]
MARKER = re.compile(r"^<!-- vmc-reference: ([a-z-]+) -->$", re.MULTILINE)
HELP_COLUMNS = "100"  # argparse wraps --help to $COLUMNS; fixed so the page does not depend on the terminal
INT_LIMITS = {2**63 - 1: "2^63 - 1", -(2**63): "-2^63", 2**31 - 1: "2^31 - 1"}


def on_page_markdown(markdown: str, page: Any, config: Any, files: Any) -> str:
    """Replace each reference marker in a page with the generated markdown."""

    def generate(match: re.Match[str]) -> str:
        name = match.group(1)
        if name not in GENERATORS:
            raise ValueError(f"{page.file.src_uri}: unknown reference {name!r} (known: {', '.join(GENERATORS)})")
        return GENERATORS[name]()

    return MARKER.sub(generate, markdown)


# ---------------------------------------------------------------------------------------------------- helpers


def _import_project() -> None:
    """Make the repository's packages importable when mkdocs runs from another environment's path."""
    if str(REPO) not in sys.path:
        sys.path.insert(0, str(REPO))


def _cell(text: object) -> str:
    """Text safe inside a markdown table cell (one line, pipes escaped)."""
    return " ".join(str(text).split()).replace("|", "\\|")


def _code(value: object) -> str:
    """A JSON value as inline code, for defaults and enum members."""
    return f"`{json.dumps(value)}`"


def _number(value: float) -> str:
    """A bound as written by a person: integers without `.0`, the usual integer limits by name."""
    if float(value).is_integer():
        as_int = int(value)
        for limit, name in INT_LIMITS.items():
            if abs(as_int - limit) <= 1024:  # JSON schema stores 2^63 - 1 as a float, rounded
                return name
        return str(as_int)
    return f"{value:g}"


def _table(header: list[str], rows: list[list[str]]) -> str:
    """A markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------- JSON schema


def _resolve(schema: dict[str, Any], root: dict[str, Any]) -> dict[str, Any]:
    """Follow a local `$ref` (`#/$defs/X` or `#/components/schemas/X`)."""
    ref = schema.get("$ref")
    if not ref:
        return schema
    node: Any = root
    for part in ref.removeprefix("#/").split("/"):
        node = node[part]
    return dict(node)


def _ref_name(schema: dict[str, Any]) -> str | None:
    ref = schema.get("$ref")
    return ref.rsplit("/", 1)[-1] if ref else None


def schema_type(schema: dict[str, Any], link: Callable[[str], str] | None = None) -> str:
    """A short type for a JSON-schema node: `integer`, `"a" \\| "b"`, `[integer, integer]`, `X \\| null`."""
    name = _ref_name(schema)
    if name:
        return link(name) if link else name
    for key in ("anyOf", "oneOf"):
        if key in schema:
            return " | ".join(schema_type(s, link) for s in schema[key])
    if "enum" in schema:
        return " | ".join(json.dumps(v) for v in schema["enum"])
    if "const" in schema:
        return json.dumps(schema["const"])
    kind = schema.get("type")
    if kind == "array":
        if "prefixItems" in schema:
            return "[" + ", ".join(schema_type(s, link) for s in schema["prefixItems"]) + "]"
        return f"list[{schema_type(schema.get('items', {}), link)}]"
    if kind == "object" and isinstance(schema.get("additionalProperties"), dict):
        return f"object of {schema_type(schema['additionalProperties'], link)}"
    if isinstance(kind, list):
        return " | ".join(kind)
    return str(kind or "any")


def _range(low: object, high: object, unit: str) -> str:
    """`1..100 chars`, `at most 32 items`, `at least 2 items`."""
    if low is not None and high is not None:
        return f"{low}..{high} {unit}"
    return f"at least {low} {unit}" if low is not None else f"at most {high} {unit}"


def schema_bounds(schema: dict[str, Any]) -> str:
    """Bounds of a node and of its members and items: `>= 1, <= 100`, `1..100 chars`, `2..32 items, each >= 1`."""
    parts: list[str] = []
    for key, op in (("minimum", ">="), ("exclusiveMinimum", ">"), ("maximum", "<="), ("exclusiveMaximum", "<")):
        if key in schema:
            parts.append(f"{op} {_number(schema[key])}")
    if "minLength" in schema or "maxLength" in schema:
        parts.append(_range(schema.get("minLength"), schema.get("maxLength"), "chars"))
    if schema.get("type") == "array":
        if "prefixItems" not in schema and ("minItems" in schema or "maxItems" in schema):
            parts.append(_range(schema.get("minItems"), schema.get("maxItems"), "items"))
        items = schema["prefixItems"][:1] if "prefixItems" in schema else [schema.get("items", {})]
        inner = schema_bounds(items[0]) if items else ""
        if inner:
            parts.append(f"each {inner}")
    for member in schema.get("anyOf", []):
        inner = schema_bounds(member)
        if inner and inner not in parts:
            parts.append(inner)
    return ", ".join(parts)


def _object_members(schema: dict[str, Any], root: dict[str, Any]) -> list[dict[str, Any]]:
    """The object schemas a field may hold (itself, or the object members of its union)."""
    members = [schema, *schema.get("anyOf", []), *schema.get("oneOf", [])]
    found = [_resolve(m, root) for m in members]
    return [m for m in found if m.get("type") == "object" and "properties" in m]


def _tags(member: dict[str, Any], tag: str) -> list[Any]:
    """The values of a discriminated union member's tag field (`kind`: "dd_2d", "dd_3d")."""
    prop = member.get("properties", {}).get(tag, {})
    return list(prop.get("enum", [])) or ([prop["const"]] if "const" in prop else [])


def field_rows(
    schema: dict[str, Any],
    root: dict[str, Any],
    prefix: str = "",
    link: Callable[[str], str] | None = None,
    only: tuple[str, list[Any]] | None = None,
) -> Iterator[list[str]]:
    """One row per field (nested objects as dotted names): name, type, default, bounds, description. A
    discriminated union's members follow its row, each field's description led by the tags it belongs to (`only`:
    the tag field, left out, and the member's tags)."""
    required = set(schema.get("required", []))
    for name, prop in schema.get("properties", {}).items():
        if only is not None and name == only[0]:
            continue
        nested = _object_members(prop, root)
        if len(nested) == 1 and "default" not in prop:
            yield from field_rows(nested[0], root, f"{prefix}{name}.", link)
            continue
        tag = prop.get("discriminator", {}).get("propertyName")
        if name in required:
            default = "required"
        elif tag and tag in prop.get("default", {}):
            default = f"{tag} {_code(prop['default'][tag])}"
        elif "default" in prop:
            default = _code(prop["default"])
        else:
            default = "see fields below" if nested else "computed"
        description = prop.get("description") or _resolve(prop, root).get("description", "")
        if only is not None:
            description = f"*{', '.join(map(str, only[1]))}*: {description}"
        if tag:
            kinds = ", ".join(_code(t) for member in nested for t in _tags(member, tag))
            description = f"{description} Its `{tag}`: {kinds}; the fields below go with the kinds they name."
        yield [
            f"`{prefix}{name}`",
            _cell(schema_type(prop, link)),
            _cell(default),
            _cell(schema_bounds(prop)),
            _cell(description),
        ]
        for member in nested if len(nested) > 1 else []:
            inner = (tag, _tags(member, tag)) if tag else None
            yield from field_rows(member, root, f"{prefix}{name}.", link, inner)


FIELD_HEADER = ["field", "type", "default", "bounds", "description"]


# ------------------------------------------------------------------------------------------------------- CLI


def _leaf_parsers(parser: argparse.ArgumentParser, path: str) -> Iterator[tuple[str, str, argparse.ArgumentParser]]:
    """(command, help, parser) of every verb, depth first, in the order `--help` lists them."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {choice.dest: choice.help or "" for choice in action._choices_actions}
            for name, sub in action.choices.items():
                command = f"{path} {name}"
                if any(isinstance(a, argparse._SubParsersAction) for a in sub._actions):
                    yield from _leaf_parsers(sub, command)
                else:
                    yield command, helps.get(name, ""), sub


def cli_reference() -> str:
    """Every `vmc` verb: a summary table, then each verb's `--help` as it prints."""
    _import_project()
    from server.cli.parser import build_parser

    saved = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = HELP_COLUMNS
    try:
        parser = build_parser()
        verbs = list(_leaf_parsers(parser, "vmc"))
        out = [
            _table(["command", "what it does"], [[f"[`{c}`](#{c.replace(' ', '-')})", _cell(h)] for c, h, _ in verbs])
        ]
        out.append(f"## vmc\n\n```text\n{parser.format_help().rstrip()}\n```")
        out += [f"## {c}\n\n```text\n{p.format_help().rstrip()}\n```" for c, _, p in verbs]
    finally:
        if saved is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = saved
    return "\n\n".join(out) + "\n"


# -------------------------------------------------------------------------------------------------- settings


def settings_reference() -> str:
    """One row per `Settings` field: its environment variable, type, default, bounds and description."""
    _import_project()
    from pydantic_core import to_jsonable_python

    from server.settings import Settings

    schema = Settings.model_json_schema()
    prefix = str(Settings.model_config.get("env_prefix", "")).upper()
    rows = []
    for name, prop in schema["properties"].items():
        field = Settings.model_fields[name]
        # Defaults from the field itself: a default_factory has no "default" in the JSON schema.
        value = None if field.is_required() else field.get_default(call_default_factory=True)
        default = "required" if field.is_required() else "unset" if value is None else _code(to_jsonable_python(value))
        rows.append(
            [
                f"`{prefix}{name.upper()}`",
                _cell(schema_type(prop)),
                _cell(default),
                _cell(schema_bounds(prop)),
                _cell(prop.get("description", "")),
            ]
        )
    return _table(["variable", "type", "default", "bounds", "description"], rows) + "\n"


# ------------------------------------------------------------------------------------------------- job kinds


def job_kinds_reference() -> str:
    """Every job kind of the catalogue: its description, its config's fields and its result's."""
    _import_project()
    from server.jobs.catalogue import BUILTIN

    kinds = BUILTIN.kinds
    out = [_table(["kind", "what it does"], [[f"[`{k.name}`](#{k.name})", _cell(k.description)] for k in kinds])]
    for kind in kinds:
        out.append(f"## {kind.name}\n\n{kind.description}")
        for title, model in (("Config", kind.config_model), ("Result", kind.result_model)):
            schema = model.model_json_schema()
            doc = " ".join((model.__doc__ or "").split())
            rows = list(field_rows(schema, schema))
            body = _table(FIELD_HEADER, rows) if rows else "No fields."
            out.append(f"**{title}** (`{model.__name__}`){': ' + doc if doc else ''}\n\n{body}")
    return "\n\n".join(out) + "\n"


# -------------------------------------------------------------------------------------------------- REST API


def _openapi() -> dict[str, Any]:
    """The app's OpenAPI document, from an app over an empty temporary data folder (nothing is started)."""
    _import_project()
    from server.api.app import create_app
    from server.settings import Settings

    with tempfile.TemporaryDirectory() as data_dir:
        return dict(create_app(Settings(data_dir=Path(data_dir)), prepare_on_start=False).openapi())


def _schema_link(name: str) -> str:
    return f"[{name}](#{name.lower()})"


def _operation(method: str, path: str, op: dict[str, Any], errors: set[str]) -> str:
    """One route: summary, description, parameters, body and responses."""
    lines = [f"### {method.upper()} `{path}`", "", f"**{op.get('summary', '')}**"]
    if op.get("description"):
        lines += ["", " ".join(op["description"].split())]
    params = op.get("parameters", [])
    if params:
        rows = [
            [
                f"`{p['name']}`",
                p["in"],
                _cell(schema_type(p.get("schema", {}), _schema_link)),
                _cell(_code(p["schema"]["default"]) if "default" in p.get("schema", {}) else ""),
                _cell(schema_bounds(p.get("schema", {}))),
                _cell(p.get("description", "")),
            ]
            for p in params
        ]
        lines += ["", _table(["parameter", "in", "type", "default", "bounds", "description"], rows)]
    body = op.get("requestBody", {}).get("content", {})
    for media, content in body.items():
        lines += ["", f"Body (`{media}`): {schema_type(content.get('schema', {}), _schema_link)}"]
    answers = []
    for code, response in op.get("responses", {}).items():
        if code in errors:
            continue
        kinds = [
            f"{schema_type(c.get('schema', {}), _schema_link)} (`{m}`)" for m, c in response.get("content", {}).items()
        ]
        answers.append(f"`{code}` {' '.join(kinds) or response.get('description', '')}")
    lines += ["", "Answers: " + "; ".join(answers) + "; errors as listed above."]
    return "\n".join(lines)


def rest_api_reference() -> str:
    """Every route grouped by its first path segment, the shared error answers, then every schema."""
    doc = _openapi()
    responses = [r for ops in doc["paths"].values() for op in ops.values() for r in op.get("responses", {}).items()]
    shared = {code: r for code, r in responses if not code.startswith("2")}
    out = [
        f"{doc['info']['title']} {doc['info']['version']}: {doc['info'].get('description', '')}",
        "## Errors\n\nEvery route may answer these:\n\n"
        + _table(
            ["status", "meaning", "body"],
            [
                [f"`{code}`", _cell(r.get("description", "")), _cell(schema_type(c.get("schema", {}), _schema_link))]
                for code, r in sorted(shared.items())
                for c in list(r.get("content", {}).values())[:1]
            ],
        ),
    ]
    group = None
    for path, ops in doc["paths"].items():
        segment = path.removeprefix("/api/v1").strip("/").split("/")[0] or "/"
        if segment != group:
            group = segment
            out.append(f"## {segment}")
        out += [_operation(method, path, op, set(shared)) for method, op in ops.items()]
    out.append("## Schemas")
    schemas = doc.get("components", {}).get("schemas", {})
    for name, schema in sorted(schemas.items()):
        doc_line = " ".join(schema.get("description", "").split())
        if "properties" in schema:
            rows = list(field_rows(schema, doc, link=_schema_link))
            body = _table(FIELD_HEADER, rows)
        else:
            body = f"{_cell(schema_type(schema, _schema_link))}"
        out.append(f"### {name}\n\n{doc_line + chr(10) + chr(10) if doc_line else ''}{body}")
    return "\n\n".join(out) + "\n"


GENERATORS: dict[str, Callable[[], str]] = {
    "cli": cli_reference,
    "settings": settings_reference,
    "job-kinds": job_kinds_reference,
    "rest-api": rest_api_reference,
}
