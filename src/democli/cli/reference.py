"""The command reference in the README, generated from --help (a test keeps it current).

python -m democli.cli.reference   rewrites the README's reference section in place
"""

from __future__ import annotations

import re
from pathlib import Path

START = "<!-- reference:start -->"
END = "<!-- reference:end -->"


def commands() -> list[list[str]]:
    import typer

    from democli.cli.app import app

    group = typer.main.get_command(app)
    out: list[list[str]] = []

    def walk(cmd, prefix: list[str]) -> None:
        subs = getattr(cmd, "commands", None)
        if subs:
            for name in cmd.list_commands(None):  # pipeline order, as democli --help lists them
                walk(subs[name], prefix + [name])
        else:
            out.append(prefix)

    walk(group, [])
    return out


def reference_markdown() -> str:
    from typer.testing import CliRunner

    from democli.cli.app import app

    runner = CliRunner()
    parts = [START, "", "## Command reference", "", "Generated from `--help` by `python -m democli.cli.reference`.", ""]
    for args in commands():
        result = runner.invoke(app, args + ["--help"], env={"COLUMNS": "100", "TERM": "dumb"})
        text = result.output.rstrip().replace("Usage: root", "Usage: democli")
        parts += [f"### democli {' '.join(args)}", "", "```", text, "```", ""]
    parts.append(END)
    return "\n".join(parts)


def update_readme(readme: Path) -> None:
    text = readme.read_text(encoding="utf-8")
    block = reference_markdown()
    if START in text:
        text = re.sub(re.escape(START) + ".*?" + re.escape(END), lambda _: block, text, flags=re.S)
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    readme.write_text(text, encoding="utf-8")


if __name__ == "__main__":
    update_readme(Path(__file__).resolve().parents[3] / "README.md")
