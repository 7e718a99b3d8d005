"""The settings table of docs/operations.md against server/core/settings.py: every setting has its row, with its
default and docstring.

The table is generated from the Settings fields and their docstrings: `python tests/server/test_settings_doc.py`
prints it, to paste into docs/operations.md's "## Settings" section.
"""

from __future__ import annotations

import re
from pathlib import Path

from server.core.settings import Settings
from trainer.options import field_docs

ROOT = Path(__file__).resolve().parents[2]
GENERATOR = "tests/server/test_settings_doc.py"
DOC = "docs/operations.md"
SECTION = "\n## Settings\n"
ROW = re.compile(r"^\| `(PREFSTUDY_[A-Z_]+)` \|")


def docstrings() -> dict[str, str]:
    """Each field's docstring: the string literal right after its annotated assignment in the Settings class."""
    return field_docs(Settings)


def cell(text: str) -> str:
    return text.replace("|", "\\|").replace("<", "&lt;").replace(">", "&gt;")


def default(value: object) -> str:
    if isinstance(value, bool):
        return "`true`" if value else "`false`"
    if value == "":
        return "empty"
    return f"`{value}`"


def table() -> str:
    docs = docstrings()
    lines = ["| Variable | Default | What it does |", "| --- | --- | --- |"]
    for name, field in Settings.model_fields.items():
        lines.append(f"| `PREFSTUDY_{name.upper()}` | {default(field.default)} | {cell(docs.get(name, ''))} |")
    return "\n".join(lines)


def settings_section() -> str:
    text = (ROOT / DOC).read_text()
    start = text.index(SECTION)
    end = text.find("\n## ", start + 1)
    return text[start : end if end != -1 else len(text)]


def test_every_setting_has_a_docstring():
    assert set(docstrings()) == set(Settings.model_fields)


def test_settings_table_lists_every_setting_as_generated():
    section = settings_section()
    rows = {m.group(1): line for line in section.splitlines() if (m := ROW.match(line))}
    expected = {f"PREFSTUDY_{name.upper()}" for name in Settings.model_fields}
    missing, unknown = sorted(expected - set(rows)), sorted(set(rows) - expected)
    assert not missing, f"{DOC}'s settings table lacks {missing}: regenerate it (python {GENERATOR})"
    assert not unknown, f"{DOC}'s settings table lists {unknown}, which are not settings"
    for line in table().splitlines()[2:]:
        name = ROW.match(line).group(1)  # type: ignore[union-attr]
        assert rows[name] == line, f"{DOC}'s row of {name} differs from the generated one:\n{rows[name]}\n{line}"


if __name__ == "__main__":
    print(table())
