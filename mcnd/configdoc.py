"""The config reference, generated from the dataclasses in mcnd/config.py.

Every field's description is its comment in the source: the trailing
comment on the field's line, or the comment lines right above it (the
first sentence of a multi-line comment). `commented_toml` is the resolved
TOML with that comment beside every key (`mcnd config show`); `markdown`
is docs/config.md (a test keeps the committed page equal to it).
"""

from __future__ import annotations

import ast
import inspect
import io
import tokenize
from dataclasses import dataclass, fields, is_dataclass

from mcnd import config as C


@dataclass(frozen=True)
class FieldDoc:
    section: str  # "mapping", or "" for the root's own keys (preset)
    name: str
    type: str  # the annotation as written
    doc: str  # one line; "" when the source has no comment


def _comments_by_line(source: str) -> dict[int, str]:
    """1-based line number -> the text of the comment on that line (without '#')."""
    out: dict[int, str] = {}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            out[tok.start[0]] = tok.string.lstrip("#").strip()
    return out


def _class_field_docs(cls: type) -> dict[str, FieldDoc]:
    """Field name -> FieldDoc for one config dataclass, read from its source."""
    lines, first = inspect.getsourcelines(cls)
    source = "".join(lines)
    tree = ast.parse(source)
    comments = _comments_by_line(source)
    code_lines = {n for n, l in enumerate(lines, 1) if l.strip() and not l.strip().startswith("#")}
    (cdef,) = [n for n in tree.body if isinstance(n, ast.ClassDef)]
    section = _section_of(cls)
    out: dict[str, FieldDoc] = {}
    for node in cdef.body:
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            continue
        name = node.target.id
        doc = ""
        # a trailing comment on any line of the statement (a wrapped default counts)
        for ln in range(node.lineno, (node.end_lineno or node.lineno) + 1):
            if ln in comments and ln in code_lines:
                doc = comments[ln]
                break
        if not doc:  # comment lines right above the field
            above = []
            ln = node.lineno - 1
            while ln >= 1 and ln in comments and ln not in code_lines:
                above.append(comments[ln])
                ln -= 1
            doc = " ".join(reversed(above))
        out[name] = FieldDoc(section, name, ast.unparse(node.annotation), doc)
    return out


def _section_of(cls: type) -> str:
    for f in fields(C.Config):
        if C.get_type_hints(C.Config)[f.name] is cls:
            return f.name
    return ""


def field_docs() -> list[FieldDoc]:
    """Every config key, in file order: the root's own keys, then each section's."""
    out = [d for d in _class_field_docs(C.Config).values() if d.name == "preset"]
    hints = C.get_type_hints(C.Config)
    for f in fields(C.Config):
        if is_dataclass(hints[f.name]):
            docs = _class_field_docs(hints[f.name])
            out += [docs[sf.name] for sf in fields(hints[f.name])]
    return out


def section_docs() -> dict[str, str]:
    """Section name -> the first line of its dataclass docstring."""
    hints = C.get_type_hints(C.Config)
    return {
        f.name: (inspect.getdoc(hints[f.name]) or "").splitlines()[0]
        for f in fields(C.Config)
        if is_dataclass(hints[f.name])
    }


def commented_toml(cfg: C.Config) -> str:
    """The TOML of `cfg` (as dumps_config) with each key's description as a comment."""
    docs = {(d.section, d.name): d.doc for d in field_docs()}
    sections = section_docs()
    out = []
    current = ""
    for line in C.dumps_config(cfg).splitlines():
        s = line.strip()
        if s.startswith("[") and s.endswith("]"):
            current = s[1:-1]
            out.append(f"{line}  # {sections[current]}" if sections.get(current) else line)
        elif "=" in s:
            doc = docs.get((current, s.split("=", 1)[0].strip()), "")
            out.append(f"{line}  # {doc}" if doc else line)
        else:
            out.append(line)
    return "\n".join(out) + "\n"


def _md_value(v: object) -> str:
    return "`" + C._toml_value(v) + "`"


def markdown() -> str:
    """docs/config.md: one table per section, defaults of every preset and the description."""
    cfgs = {p: C.make_config(p) for p in C.PRESETS}
    sections = section_docs()
    out = [
        "# Configuration reference",
        "",
        "Generated from the dataclasses in `mcnd/config.py` (`mcnd config show --markdown`);",
        "a test keeps this page current. Every key can be set in a TOML file",
        "(`--config F.toml`, sections as below) or on the command line",
        "(`--set section.key=value`); `mcnd config show --preset P` prints the",
        "resolved TOML with these descriptions as comments.",
        "",
        "`preset`: " + ", ".join(f"`{p}`" for p in C.PRESETS) + " (default `cpu`).",
    ]
    by_section: dict[str, list[FieldDoc]] = {}
    for d in field_docs():
        by_section.setdefault(d.section, []).append(d)
    for name, docs in by_section.items():
        if not name:
            continue
        out += ["", f"## [{name}]", "", sections.get(name, ""), ""]
        out.append("| key | type | " + " | ".join(C.PRESETS) + " | description |")
        out.append("|---|---|" + "---|" * len(C.PRESETS) + "---|")
        for d in docs:
            vals = [_md_value(getattr(getattr(cfgs[p], name), d.name)) for p in C.PRESETS]
            desc = d.doc.replace("|", "\\|")
            out.append(f"| `{d.name}` | `{d.type}` | " + " | ".join(vals) + f" | {desc} |")
    return "\n".join(out) + "\n"
