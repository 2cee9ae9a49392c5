"""mkdocs hooks (mkdocs.yml `hooks:`): the flag reference generated from the code, and the committed reports.

- ``flags.md`` is generated from the ``Args`` dataclasses (each script's own fields, and the shared
  ``experiment.RunArgs`` and ``experiment.PrecisionArgs``) and the docstring under each field, which tyro shows as
  ``--help``; ``python docs/hooks.py`` rewrites it. The build stops when the committed page differs from what the
  code gives (and a test fails), so a flag added to a script cannot be missing from the docs.
- ``results/**`` (each experiment's ``report.md``, its notes and plots) joins the site under ``results/``, so that
  the results pages link the committed reports themselves rather than copies.

"""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ["dosac", "sac", "td3", "ddpg", "ppo", "rpo", "ace"]
SHARED = [("experiment.py", "RunArgs", "Shared by every script"),
          ("experiment.py", "PrecisionArgs", "Precision (SAC, DoSAC, TD3, DDPG, ACE)")]


def dataclass_fields(path: Path, name: str) -> list[tuple[str, str, str, str]]:
    """(field, default as written, docstring, annotation) of each annotated field of class ``name`` in ``path``, in order."""
    tree = ast.parse(path.read_text())
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == name)
    out, body = [], cls.body
    for i, node in enumerate(body):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            doc = ""
            if i + 1 < len(body) and isinstance(body[i + 1], ast.Expr) and isinstance(body[i + 1].value, ast.Constant):
                doc = " ".join(str(body[i + 1].value.value).split())
            default = ast.unparse(node.value) if node.value is not None else ""
            out.append((node.target.id, default, doc, ast.unparse(node.annotation)))
    return out


def flag(field: str, annotation: str) -> str:
    name = "--" + field.replace("_", "-")
    return f"{name} / --no-{field.replace('_', '-')}" if annotation == "bool" else name


def table(rows) -> list[str]:
    lines = ["| flag | default | meaning |", "|---|---|---|"]
    for field, default, doc, annotation in rows:
        if field == "exp_name":
            default = "the script's file name without .py"
        cell = lambda s: s.replace("|", "\\|")  # noqa: E731
        lines.append(f"| `{flag(field, annotation)}` | `{cell(default)}` | {cell(doc)} |")
    return lines


def flags_page() -> str:
    lines = ["# Flags", "",
             "Generated from the code (`python docs/hooks.py`; the docs build and the tests check it is current): each script's `Args` and the docstring under "
             "each field, the text `--help` shows. Every script takes the shared flags; the tables below them list "
             "what each script adds. Booleans take `--flag` and `--no-flag`; tuples take several values "
             "(`--eval-confounder-stds 0.3 0.6`).", ""]
    for file, cls, title in SHARED:
        lines += [f"## {title}", "", f"`{file}`, `{cls}`.", "", *table(dataclass_fields(ROOT / file, cls)), ""]
    for script in SCRIPTS:
        path = ROOT / f"{script}_continuous_action.py"
        lines += [f"## `{path.name}`", "", *table(dataclass_fields(path, "Args")), ""]
    return "\n".join(lines)


FLAGS_PAGE = ROOT / "docs" / "flags.md"


def on_pre_build(config):
    from mkdocs.exceptions import PluginError

    if not FLAGS_PAGE.is_file() or FLAGS_PAGE.read_text() != flags_page():
        raise PluginError("docs/flags.md is out of date with the scripts' Args: run python docs/hooks.py")


def on_files(files, config):
    from mkdocs.structure.files import File

    for path in sorted((ROOT / "results").rglob("*")):
        if path.is_file() and path.suffix in (".md", ".png") and "runs" not in path.relative_to(ROOT).parts:
            files.append(File.generated(config, path.relative_to(ROOT).as_posix(), abs_src_path=str(path)))
    return files


if __name__ == "__main__":
    FLAGS_PAGE.write_text(flags_page())
    print(f"wrote {FLAGS_PAGE.relative_to(ROOT)}")
