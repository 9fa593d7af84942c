"""Sphinx directives that render diffsub's own metadata, so the docs cannot drift from it.

* ``click-reference``: every ``diffsub`` command, its usage and its parameters, read from
  the click group at build time (the CLI reference page).
* ``solver-registry``: the solver registry (``solvers.available``), kind and typed options;
  the role ``solver-default`` renders one option's default (``dcsg.tau``) in prose.
* ``config-keys``: the sweep configuration keys (``comparisons.tooling.config``) with types and
  defaults, and the ``diffsub compare`` flag each one equals.
* ``preset-files``: the TOML text of every shipped preset.
* ``package-api``: ``automodule`` for every public submodule of a package, one section
  each, so a new module is documented without editing the docs.
* ``results-toctree``: a toctree of the pages ``diffsub report`` has written into
  ``results/`` (in a fixed order, then any others), with a note while there are none.

Everything here builds docutils nodes directly (no text is re-parsed as markup), so help
strings and descriptions never produce markup warnings.
"""

from __future__ import annotations

import importlib
import inspect
import pkgutil
from importlib import resources
from pathlib import Path
from typing import Any

from docutils import nodes
from docutils.parsers.rst import directives
from docutils.statemachine import StringList
from sphinx.application import Sphinx
from sphinx.directives.other import TocTree
from sphinx.util.docutils import SphinxDirective

# The order the results section lists the pages that ``diffsub report`` (and the bench)
# write; any other page found in results/ follows, alphabetically.
RESULTS_ORDER = ["e3_regret", "noise_study", "e3_losses", "runtime", "runtime_losses",
                 "e1_algorithms", "e2_qualitative", "performance"]


# ---------------------------------------------------------------------------- helpers
def inline(text: str) -> list[nodes.Node]:
    """Plain text with ```code``` / ``code`` spans as literals; nothing else is markup."""
    out: list[nodes.Node] = []
    for i, part in enumerate(text.replace("``", "`").split("`")):
        if part:
            out.append(nodes.literal(part, part) if i % 2 else nodes.Text(part))
    return out


def paragraphs(text: str) -> list[nodes.Node]:
    """Blank-line separated paragraphs of ``text`` (click's ``\\b`` markers dropped)."""
    body = inspect.cleandoc(text or "")
    out = []
    for block in body.split("\n\n"):
        lines = [line for line in block.splitlines() if line.strip() != "\b"]
        if lines:
            out.append(nodes.paragraph("", "", *inline(" ".join(s.strip() for s in lines))))
    return out


def table(header: list[str], rows: list[list[Any]], widths: list[int]) -> nodes.table:
    """A docutils table; a cell is a string, a node or a list of nodes."""
    tgroup = nodes.tgroup(cols=len(header))
    for width in widths:
        tgroup += nodes.colspec(colwidth=width)

    def row(cells: list[Any]) -> nodes.row:
        r = nodes.row()
        for cell in cells:
            entry = nodes.entry()
            if isinstance(cell, str):
                entry += nodes.paragraph("", "", *inline(cell))
            elif isinstance(cell, nodes.Node):
                entry += cell
            else:
                for item in cell:
                    entry += item
            r += entry
        return r

    thead = nodes.thead()
    thead += row(header)
    tbody = nodes.tbody()
    for cells in rows:
        tbody += row(cells)
    tgroup += thead
    tgroup += tbody
    t = nodes.table()
    t += tgroup
    return t


def section(title: str, ident: str) -> nodes.section:
    """A section with a literal title and a stable id."""
    sec = nodes.section("", ids=[nodes.make_id(ident)], names=[nodes.fully_normalize_name(ident)])
    sec += nodes.title("", "", nodes.literal(title, title))
    return sec


def code(text: str) -> nodes.paragraph:
    """A paragraph holding one literal (a table cell)."""
    return nodes.paragraph("", "", nodes.literal(text, text))


def literal_lines(lines: list[str]) -> list[nodes.Node]:
    """One literal paragraph per line (for table cells listing options)."""
    return [code(s) for s in lines] or [nodes.paragraph("", "none")]


# ------------------------------------------------------------------------------ CLI
def _metavar(param: Any, ctx: Any) -> str:
    try:
        return param.make_metavar(ctx)  # click >= 8.2
    except TypeError:
        return param.make_metavar()  # click 8.1


def describe_cli(group: Any, prog: str = "diffsub") -> list[dict[str, Any]]:
    """``[{name, usage, help, params: [{kind, flags, opts, help}]}]`` for every command.

    ``opts`` lists every spelling of an option (``--run-dir``, ``-h``); ``flags`` is the
    help record's first column (the spellings with the metavar), as ``--help`` shows it.
    """
    import click

    root = click.Context(group, info_name=prog, **(group.context_settings or {}))
    out = []
    for name in group.commands:  # declaration order, as in the module docstring
        cmd = group.get_command(root, name)
        ctx = click.Context(cmd, info_name=name, parent=root)
        help_option = cmd.get_help_option(ctx)
        params = []
        for p in cmd.get_params(ctx):
            if p is help_option:
                continue
            if isinstance(p, click.Argument):
                params.append({"kind": "argument", "flags": _metavar(p, ctx), "opts": [],
                               "help": "required" if p.required else "optional"})
            else:
                record = p.get_help_record(ctx)
                if record is None:  # hidden option
                    continue
                text = record[1]
                if not text and isinstance(p.type, click.Choice):
                    text = "one of " + ", ".join(map(str, p.type.choices))
                params.append({"kind": "flag" if p.is_flag else "option", "flags": record[0],
                               "opts": [*p.opts, *p.secondary_opts], "help": text})
        usage = " ".join([prog, name, *cmd.collect_usage_pieces(ctx)])
        out.append({"name": name, "usage": usage, "help": cmd.help or "", "params": params})
    return out


class ClickReference(SphinxDirective):
    """``click-reference``: a section per command of ``comparisons.tooling.cli.cli``."""

    has_content = False

    def run(self) -> list[nodes.Node]:
        from comparisons.tooling.cli import cli

        out: list[nodes.Node] = []
        for command in describe_cli(cli):
            sec = section(f"diffsub {command['name']}", f"cli-{command['name']}")
            sec += paragraphs(command["help"])
            sec += nodes.literal_block(command["usage"], command["usage"], language="text")
            rows = [[code(p["flags"]), p["kind"], p["help"] or ""] for p in command["params"]]
            if rows:
                sec += table(["parameter", "kind", "description"], rows, [30, 10, 60])
            out.append(sec)
        return out


# -------------------------------------------------------------------------- solvers
class SolverRegistry(SphinxDirective):
    """``solver-registry``: one row per registered solver."""

    has_content = False

    def run(self) -> list[nodes.Node]:
        from solvers import available, get, options_of

        rows = []
        for name, description in available().items():
            kind = "differentiable" if get(name).differentiable else "discrete"
            constraints = "k, groups" if get(name).supports_groups else "k"
            opts = [f"{opt}: {tp} = {default!r}" for opt, tp, default in options_of(name)]
            rows.append([code(name), kind, constraints, description, literal_lines(opts)])
        return [table(["name", "kind", "constraints", "description",
                       "options (type = default)"], rows, [13, 11, 9, 36, 31])]


def solver_default_role(name: str, rawtext: str, text: str, lineno: int, inliner: Any,
                        options: dict[str, Any] | None = None,
                        content: list[str] | None = None) -> tuple[list[Any], list[Any]]:
    """``{solver-default}`SOLVER.OPTION``` renders that option's default, read at build time.

    Prose that states a default cannot drift from the code; an unknown solver or option is
    an error, so ``sphinx-build -W`` catches a renamed option.
    """
    from solvers import options_of

    solver, _, option = text.strip().rpartition(".")
    try:
        defaults = {opt: default for opt, _, default in options_of(solver)}
        value = repr(defaults[option])
    except (ValueError, KeyError):
        msg = inliner.reporter.error(f"solver-default: no option {text!r} (SOLVER.OPTION)",
                                     line=lineno)
        return [inliner.problematic(rawtext, rawtext, msg)], [msg]
    return [nodes.literal(rawtext, value)], []


# --------------------------------------------------------------------------- config
class ConfigKeys(SphinxDirective):
    """``config-keys``: the TOML keys of a sweep, their flags, types and defaults."""

    has_content = False

    def run(self) -> list[nodes.Node]:
        from comparisons.tooling.config import CELL_KEYS, RUN_KEYS

        def rows(keys: dict[str, tuple[type, Any]], axis: str) -> list[list[Any]]:
            return [[code(k), code(flag), tp.__name__, code(repr(default)), axis]
                    for k, (tp, default) in keys.items()
                    for flag in ["--" + k.replace("_", "-")]]

        body = rows(CELL_KEYS, "yes") + rows(RUN_KEYS, "no")
        return [table(["TOML key", "flag", "type", "default", "grid axis"], body,
                      [18, 20, 10, 22, 12])]


class PresetFiles(SphinxDirective):
    """``preset-files``: the text of each shipped preset, as a TOML block."""

    has_content = False

    def run(self) -> list[nodes.Node]:
        from comparisons.tooling.config import preset_names

        out: list[nodes.Node] = []
        folder = resources.files("comparisons.tooling") / "presets"
        for name in preset_names():
            text = (folder / f"{name}.toml").read_text().rstrip()
            label = f"comparisons/tooling/presets/{name}.toml"
            out.append(nodes.paragraph("", "", nodes.strong(name, name), nodes.Text(": "),
                                       nodes.literal(label, label)))
            out.append(nodes.literal_block(text, text, language="toml"))
        return out


# ------------------------------------------------------------------------------ API
def public_modules(package: str, order: list[str] | None = None) -> list[str]:
    """Public submodules of ``package``: those in ``order`` first, then the rest sorted."""
    pkg = importlib.import_module(package)
    found = sorted(m.name for m in pkgutil.iter_modules(pkg.__path__)
                   if not m.name.startswith("_"))
    first = [name for name in (order or []) if name in found]
    return [f"{package}.{name}" for name in first + [n for n in found if n not in first]]


class PackageAPI(SphinxDirective):
    """``package-api PACKAGE``: ``automodule`` of each public submodule, one section each.

    Use it from reStructuredText (in MyST: inside an ``eval-rst`` block): the generated
    ``automodule`` directives are parsed as reStructuredText.
    """

    required_arguments = 1
    option_spec = {"order": directives.unchanged}  # noqa: RUF012 (docutils' interface)

    def run(self) -> list[nodes.Node]:
        order = (self.options.get("order") or "").split()
        out: list[nodes.Node] = []
        for module in public_modules(self.arguments[0], order):
            sec = section(module, f"api-{module}")
            content = StringList([f".. automodule:: {module}", "   :members:",
                                  "   :show-inheritance:", ""], source=f"<api {module}>")
            self.state.nested_parse(content, self.content_offset, sec)
            out.append(sec)
        return out


# -------------------------------------------------------------------------- results
def result_pages(srcdir: str | Path) -> list[str]:
    """Docnames of the pages under ``results/``: the known order, then the rest sorted."""
    folder = Path(srcdir) / "results"
    found = sorted(p.stem for p in folder.glob("*.md") if p.stem != "index")
    first = [name for name in RESULTS_ORDER if name in found]
    return first + [name for name in found if name not in first]


class ResultsToctree(TocTree):
    """``results-toctree``: a toctree over ``results/*.md`` that never matches nothing.

    A plain ``:glob:`` toctree warns ("didn't match any documents") before the first
    report is written, which ``sphinx-build -W`` turns into an error; this one lists
    what exists and, while nothing does, says how to generate it.
    """

    has_content = False

    def run(self) -> list[nodes.Node]:
        pages = result_pages(self.env.srcdir)
        if not pages:
            note = nodes.note()
            note += nodes.paragraph("", "", *inline(
                "No results have been generated in this copy of the documentation yet: "
                "run the commands above, then `diffsub report RUN_DIR --out docs/results` "
                "for each run, and rebuild."))
            return [note]
        self.content = StringList(pages, source=self.get_source_info()[0])
        self.options.setdefault("maxdepth", 1)
        return super().run()


def _results_outdated(app: Sphinx, env: Any, added: set[str], changed: set[str],
                      removed: set[str]) -> list[str]:
    """Re-read results/index on every build: its toctree depends on which pages exist."""
    return ["results/index"] if "results/index" in env.found_docs else []


def setup(app: Sphinx) -> dict[str, Any]:
    """Register the directives."""
    app.add_directive("click-reference", ClickReference)
    app.add_directive("solver-registry", SolverRegistry)
    app.add_directive("config-keys", ConfigKeys)
    app.add_directive("preset-files", PresetFiles)
    app.add_directive("package-api", PackageAPI)
    app.add_directive("results-toctree", ResultsToctree)
    app.add_role("solver-default", solver_default_role)
    app.connect("env-get-outdated", _results_outdated)
    return {"version": "1.0", "parallel_read_safe": True, "parallel_write_safe": True}
