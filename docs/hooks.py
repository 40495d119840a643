"""MkDocs hooks: pages generated from the code at build time, so that they cannot drift from it.

A page asks for generated content with an HTML comment on a line of its own:

``<!-- pointenet:cli -->``
    the reference of every ``pointenet`` sub-command, nested ones included (e.g. ``detect eval``),
    walked from the argparse parser of :func:`pointenet.cli.main.build_parser`;
``<!-- pointenet:detect-actions -->``
    the actions of ``pointenet detect`` present in this build, with their one-line help;
``<!-- pointenet:presets -->``
    tables of the shipped presets (``pointenet/configs/*.yaml``), parameter counts computed by
    building each model, followed by each preset's YAML;
``<!-- pointenet:task-presets TASK -->``
    the presets of one task (``classification``, ``partseg``, ``detection``) in a table;
``<!-- pointenet:model-args -->``
    the keyword arguments (``model:`` keys) of every registered model, with their defaults;
``<!-- pointenet:docstring NAME -->``
    the whole docstring of module, class or function ``NAME``, reST literal blocks and simple
    tables turned into Markdown;
``<!-- pointenet:module NAME -->``
    the public names of module ``NAME`` with the first line of their docstrings, or a note that
    the module is not part of this build.

Equations (``\\( ... \\)`` inline, ``\\[ ... \\]`` display, or ``$ ... $`` / ``$$ ... $$``; found
by ``pymdownx.arithmatex``, which keeps them out of Markdown's way) are converted to MathML here,
at build time, with ``latex2mathml``: browsers render MathML natively, so the site needs no
script and no network to show them. An equation that does not convert, or that uses a command
the converter does not know, fails the build.

Registered in ``mkdocs.yml`` under ``hooks:``.
"""

from __future__ import annotations

import argparse
import functools
import html
import importlib
import importlib.util
import inspect
import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MARKER = re.compile(r"^<!-- pointenet:([a-z-]+)(?: ([\w.]+))? -->$", re.MULTILINE)
USAGE_WIDTH = 78


def _import_pointenet() -> None:
    if importlib.util.find_spec("pointenet") is None:  # a checkout that is not installed
        sys.path.insert(0, str(ROOT / "src"))


# --- CLI reference -------------------------------------------------------------------------------

def _cell(text: str) -> str:
    """Text (plain, or reST-ish docstring text) safe inside a Markdown table cell: one line, ``|``
    escaped, ``<``/``>``/``&`` escaped outside code spans, ``:role:`x``` reduced to ``x``."""
    text = re.sub(r":[a-z]+:`~?", "`", " ".join(str(text).split()))
    parts = re.split(r"(``[^`]+``|`[^`]+`)", text)
    for i in range(0, len(parts), 2):  # outside code spans (a pipe inside one splits no cell)
        parts[i] = html.escape(parts[i], quote=False).replace("|", "\\|")
    return "".join(parts)


def _help_text(action: argparse.Action) -> str:
    text = action.help or ""
    if "%" in text:  # argparse's own expansion: %(default)s, %(prog)s, ...
        params = {k: v for k, v in vars(action).items() if v is not argparse.SUPPRESS}
        params.update({k: getattr(v, "__name__", v) for k, v in params.items() if callable(v)})
        try:
            text = text % params
        except (KeyError, TypeError, ValueError):
            pass
    return text


NARGS = {"*": "zero or more", "+": "one or more", "?": "value optional"}


def _argument_row(action: argparse.Action, groups: dict[int, argparse._MutuallyExclusiveGroup]) -> str:
    if action.option_strings:
        metavar = action.metavar or (action.dest.upper() if action.choices is None else None)
        suffix = f" {metavar}" if action.nargs != 0 and metavar else ""
        name = ", ".join(f"`{s}{suffix}`" for s in action.option_strings)
    else:
        name = f"`{action.metavar or action.dest}`"
    details = []
    if action.choices is not None:
        details.append("one of " + ", ".join(f"`{c}`" for c in action.choices))
    if action.nargs in NARGS:
        details.append(NARGS[action.nargs])
    if action.required and action.option_strings:
        details.append("required")
    group = groups.get(id(action))
    if group is not None:
        others = [a.option_strings[0] for a in group._group_actions if a is not action and a.option_strings]
        details.append("not with " + " / ".join(f"`{o}`" for o in others)
                       + ("; one of them is required" if group.required else ""))
    default = action.default
    if (action.option_strings and action.nargs != 0 and default is not None and default is not False
            and default is not argparse.SUPPRESS):
        details.append(f"default `{default}`")
    return f"| {name} | {_cell(_help_text(action))} | {_cell('; '.join(details))} |"


def _subcommands(parser: argparse.ArgumentParser):
    """``(name, help, sub-parser)`` of each sub-command of ``parser``, in definition order."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help for a in action._choices_actions}
            for name, sub in action.choices.items():
                yield name, helps.get(name) or "", sub


def _command_section(parser: argparse.ArgumentParser, words: list[str], help_line: str) -> list[str]:
    parser.formatter_class = lambda prog: argparse.HelpFormatter(prog, width=USAGE_WIDTH)
    title = " ".join(words)
    level = "#" * min(len(words), 6)
    out = [f"{level} `{title}`", ""]
    if help_line:
        out += [_cell(help_line[0].upper() + help_line[1:] + ("" if help_line.endswith(".") else ".")), ""]
    if parser.description and parser.description != help_line:
        out += [_cell(parser.description), ""]
    out += ["```text", parser.format_usage().strip(), "```", ""]
    groups = {id(a): g for g in parser._mutually_exclusive_groups for a in g._group_actions}
    rows = [_argument_row(a, groups) for a in parser._actions
            if not isinstance(a, (argparse._HelpAction, argparse._SubParsersAction))]
    if rows:
        out += ["| argument | meaning | details |", "| --- | --- | --- |", *rows, ""]
    subs = list(_subcommands(parser))
    if subs:
        out += ["Sub-commands: " + ", ".join(f"`{' '.join(words[1:] + [n])}`" for n, _, _ in subs) + ".", ""]
    for name, sub_help, sub in subs:
        out += _command_section(sub, words + [name], sub_help)
    return out


def cli_reference() -> str:
    _import_pointenet()
    from pointenet.cli.main import build_parser

    parser = build_parser()
    parser.prog = "pointenet"
    lines = []
    for name, help_line, sub in _subcommands(parser):
        lines += _command_section(sub, ["pointenet", name], help_line)
    return "\n".join(lines).rstrip() + "\n"


def detect_actions() -> str:
    _import_pointenet()
    from pointenet.cli.main import build_parser

    detect = dict((n, p) for n, _, p in _subcommands(build_parser())).get("detect")
    actions = list(_subcommands(detect)) if detect is not None else []
    if not actions:
        return "*No `pointenet detect` actions are present in this build.*\n"
    rows = [f"| `pointenet detect {n}` | {_cell(h)} |" for n, h, _ in actions]
    return "\n".join(["| command | what it does |", "| --- | --- |", *rows]) + "\n"


# --- presets -------------------------------------------------------------------------------------

def _short(value) -> str:
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join("–" if v is None else str(v) for v in value) + "]"
    return "–" if value is None else str(value)


def _first_sentence(yaml_text: str) -> str:
    """The first sentence of the comment block that opens a preset file."""
    lines = []
    for line in yaml_text.splitlines():
        if not line.startswith("#"):
            break
        lines.append(line.lstrip("#").strip())
    text = " ".join(lines)
    for end in re.finditer(r"\.(?=\s+[A-Z(`]|$)", text):
        word = text[: end.start()].rsplit(" ", 1)[-1].lstrip("(")
        if word.lower() not in ABBREVIATIONS:
            return text[: end.end()]
    return text


ABBREVIATIONS = {"tab", "eq", "eqs", "fig", "al", "e.g", "i.e", "cf", "vs", "sec"}


def _outputs(m: dict) -> str:
    if "num_parts" in m:
        return f"{m['num_parts']} parts / {m['num_categories']} categories"
    if "num_classes" in m:
        return f"{m['num_classes']} classes"
    if isinstance(m.get("classes"), list):
        return ", ".join(m["classes"])
    return "–"


@functools.lru_cache(maxsize=None)
def _preset_info() -> tuple[dict, ...]:
    """Per shipped preset: name, text, parsed config, task and trainable parameter count."""
    _import_pointenet()
    from importlib import resources

    import torch
    import yaml

    from pointenet.models import create_model, list_presets
    from pointenet.models.registry import model_task

    torch.manual_seed(0)
    info = []
    for name in list_presets():
        text = (resources.files("pointenet") / "configs" / f"{name}.yaml").read_text()
        cfg = yaml.safe_load(text)
        params = sum(p.numel() for p in create_model(preset=name).parameters() if p.requires_grad)
        info.append({"name": name, "text": text, "cfg": cfg, "params": params,
                     "task": model_task(cfg["model"]["name"]) or "–"})
    return tuple(info)


def _preset_row(p: dict) -> str:
    m = p["cfg"]["model"]
    inputs = _short(m["input_features"]) if "input_features" in m else (
        f"{m['in_channels']} channels" if "in_channels" in m else "[xyz]")
    return (f"| `{p['name']}` | {p['task']} | `{m['name']}` | {_cell(_outputs(m))} | {inputs} | "
            f"{m.get('num_points', '–')} | {p['params']:,} |")


def _preset_notes(info) -> list[str]:
    """One bullet per preset: the first sentence of its file's opening comment."""
    return [f"- `{p['name']}`: {_cell(_first_sentence(p['text']))}" for p in info]


PRESET_HEADER = ["| preset | task | model | outputs | input | points | trainable parameters |",
                 "| --- | --- | --- | --- | --- | --- | --- |"]


def task_presets(task: str) -> str:
    """The table of the shipped presets of one task (``classification``, ``partseg``, ``detection``)."""
    info = [p for p in _preset_info() if p["task"] == task]
    if not info:
        return f"*No `{task}` presets are shipped in this build.*\n"
    return "\n".join(PRESET_HEADER + [_preset_row(p) for p in info] + [""] + _preset_notes(info)) + "\n"


def presets() -> str:
    rows, encoder_rows, train_rows, yaml_blocks = [], [], [], []
    for p in _preset_info():
        name, m = p["name"], p["cfg"]["model"]
        d, t = p["cfg"].get("data", {}), p["cfg"].get("train", {})
        rows.append(_preset_row(p))
        if "embed_dim" in m:
            stages = len(m["reducers"]) if "reducers" in m else m.get("num_stages")
            encoder_rows.append(
                f"| `{name}` | {m['embed_dim']} | {m.get('k')} | {stages} | {_short(m.get('reducers', '–'))} | "
                f"{_short(m.get('surface_neighbours', '–'))} | {m.get('aggregation', '–')} | "
                f"{m.get('maa_tail', '–')} | {m.get('surface_embedding', '–')} |")
        optimiser = "lr" in t
        train_rows.append(
            f"| `{name}` | `{d.get('spec', '–')}` | {t.get('epochs', '–')} | {t.get('batch_size', '–')} | "
            f"{t.get('optimizer', 'sgd' if optimiser else '–')} | {t.get('lr', '–')} | "
            f"{t.get('scheduler', 'cosine' if optimiser else '–')} | {t.get('weight_decay', 0 if optimiser else '–')} | "
            f"{_short(t.get('augment', '–'))} |")
        yaml_blocks += [f"### `{name}`", "", "```yaml", p["text"].rstrip(), "```", ""]
    out = [*PRESET_HEADER, *rows, "", *_preset_notes(_preset_info()), "",
           "The MGE encoder of the PointeNet and Point-NN presets (per stage: points divided by "
           "`reducers`, channels multiplied by `dim_expansion`):", "",
           "| preset | embed | k | stages | reducers | surface neighbours | aggregation | MAA tail | surface embedding |",
           "| --- | --- | --- | --- | --- | --- | --- | --- | --- |", *encoder_rows, "",
           "Training recipes (the `train:` section; `–`: not set, the preset trains no weights):", "",
           "| preset | `--data` default | epochs | batch | optimizer | lr | scheduler | weight decay | augment |",
           "| --- | --- | --- | --- | --- | --- | --- | --- | --- |", *train_rows, "",
           "## The preset files", "", *yaml_blocks]
    return "\n".join(out).rstrip() + "\n"


def _default(value) -> str:
    if value is inspect.Parameter.empty:
        return "required"
    try:
        return f"`{json.dumps(list(value) if isinstance(value, tuple) else value)}`"
    except TypeError:
        return f"`{value!r}`"


def model_args() -> str:
    """One table per registered model: its keyword arguments (the ``model:`` keys) and defaults."""
    _import_pointenet()
    import dataclasses

    from pointenet.models import registry
    from pointenet.nn import StageConfig

    per_stage = {"in_dim", "out_dim", "blocks", "surface_neighbours"}
    out = []
    for name in registry.list_models():
        cls = registry._MODELS[name]
        out += [f"### `{name}`", "", _cell((inspect.getdoc(cls) or "").split("\n\n")[0]), "",
                "| key | default |", "| --- | --- |"]
        extra = False
        for p in inspect.signature(cls).parameters.values():
            if p.kind is inspect.Parameter.VAR_KEYWORD:
                extra = p.name == "stage_kwargs"  # passed on to MGE's stages
                continue
            out.append(f"| `{p.name}` | {_default(p.default)} |")
        if extra:  # passed on to every MLGA stage
            for f in dataclasses.fields(StageConfig):
                if f.name not in per_stage:
                    out.append(f"| `{f.name}` (every stage) | {_default(f.default)} |")
        out.append("")
    return "\n".join(out).rstrip() + "\n"


# --- module summaries ----------------------------------------------------------------------------

def module_summary(name: str) -> str:
    _import_pointenet()
    try:
        module = importlib.import_module(name)
    except ModuleNotFoundError as err:
        if err.name and name.startswith(err.name):
            return f"*`{name}` is not part of this build yet.*\n"
        raise
    names = getattr(module, "__all__", None) or [
        n for n, v in vars(module).items()
        if not n.startswith("_") and (inspect.isclass(v) or inspect.isfunction(v))
        and getattr(v, "__module__", None) == name]
    rows = []
    for n in names:
        doc = inspect.getdoc(getattr(module, n)) or ""
        rows.append(f"| `{name}.{n}` | {_cell(doc.split(chr(10) + chr(10))[0])} |")
    head = (inspect.getdoc(module) or "").split("\n\n")[0]
    body = ["| name | what it is |", "| --- | --- |", *rows] if rows else []
    return "\n".join([_cell(head), "", *body]).strip() + "\n"


def _rst_table(lines: list[str]) -> list[str]:
    """A reST simple table (``===  ===`` borders) as a Markdown table."""
    border = lines[0]
    spans, start = [], None
    for i, ch in enumerate(border + " "):
        if ch == "=" and start is None:
            start = i
        elif ch != "=" and start is not None:
            spans.append((start, i))
            start = None
    cells = []
    for line in lines:
        if set(line.strip()) <= {"=", " "}:
            continue
        bounds = [a for a, _ in spans[1:]] + [None]
        cells.append([line[a:b].strip() for (a, _), b in zip(spans, bounds)])
    out = ["| " + " | ".join(cells[0]) + " |", "|" + " --- |" * len(spans)]
    return out + ["| " + " | ".join(r) + " |" for r in cells[1:]]


def rst_to_markdown(doc: str) -> str:
    """The docstring conventions of this package, as Markdown: ``::`` literal blocks become fenced
    code, simple tables become Markdown tables, ``:role:`x``` becomes ```x```."""
    doc = re.sub(r":[a-z]+:`~?([^`]+)`", r"`\1`", doc)
    lines, out, i = doc.splitlines(), [], 0
    while i < len(lines):
        line = lines[i]
        if re.fullmatch(r"=+( +=+)+", line.strip()):  # simple table: three borders
            j, borders = i, 0
            while j < len(lines) and borders < 3:
                borders += bool(re.fullmatch(r"=+( +=+)+", lines[j].strip()))
                j += 1
            out += _rst_table(lines[i:j])
            i = j
            continue
        if line.rstrip().endswith("::"):
            text = line.rstrip()[:-2].rstrip()
            if text:
                out.append(text + ":")
            j = i + 1
            while j < len(lines) and not lines[j].strip():
                j += 1
            block = []
            while j < len(lines) and (not lines[j].strip() or lines[j].startswith((" ", "\t"))):
                block.append(lines[j])
                j += 1
            while block and not block[-1].strip():
                block.pop()
            indent = min(len(b) - len(b.lstrip()) for b in block if b.strip()) if block else 0
            out += ["", "```text", *[b[indent:] for b in block], "```", ""]
            i = j
            continue
        out.append(line)
        i += 1
    return "\n".join(out)


def docstring(name: str) -> str:
    """The whole docstring of module, class or function ``name``, as Markdown."""
    _import_pointenet()
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:n]))
        except ModuleNotFoundError:
            continue
        for attr in parts[n:]:
            obj = getattr(obj, attr)
        break
    else:
        raise ValueError(f"cannot import {name}")
    return rst_to_markdown(inspect.getdoc(obj) or "") + "\n"


GENERATORS = {"cli": cli_reference, "detect-actions": detect_actions, "presets": presets,
              "model-args": model_args}


# --- equations ----------------------------------------------------------------------------------

MATH = re.compile(r'<(div|span) class="arithmatex">\s*\\([\[(])(.*?)\\[\])]\s*</\1>', re.DOTALL)
UNSUPPORTED = re.compile(r"\\|mathspace\"")  # an unknown command, or a named space browsers ignore


@functools.lru_cache(maxsize=None)
def _latex_converter():
    try:
        from latex2mathml.converter import convert
    except ImportError as err:
        raise ImportError("the documentation renders its equations at build time with latex2mathml: "
                          "pip install -e '.[docs]' (or pip install latex2mathml)") from err
    return convert


def latex_to_mathml(tex: str, display: bool) -> str:
    """One LaTeX equation as a MathML ``<math>`` element (``display="block"`` or ``"inline"``).
    Raises ``ValueError`` if the converter fails or leaves LaTeX it does not know in its output."""
    try:
        mathml = _latex_converter()(tex, display="block" if display else "inline")
    except Exception as err:  # the converter's own exceptions have no common base class
        raise ValueError(f"cannot convert {tex!r} to MathML: {type(err).__name__} {err}") from err
    bad = UNSUPPORTED.search(mathml)
    if bad:
        raise ValueError(f"cannot convert {tex!r} to MathML: unsupported LaTeX near "
                         f"{mathml[max(0, bad.start() - 40): bad.end() + 20]!r}")
    return mathml


def render_math(page_html: str, where: str = "") -> str:
    """Every equation of a page's HTML, as wrapped by ``pymdownx.arithmatex`` (generic mode),
    replaced by MathML inside the same ``div`` / ``span``."""
    def replace(match: re.Match) -> str:
        tag, display, tex = match.group(1), match.group(2) == "[", html.unescape(match.group(3))
        try:
            mathml = latex_to_mathml(tex.strip(), display)
        except ValueError as err:
            raise ValueError(f"{where}: {err}") from err
        return f'<{tag} class="arithmatex">{mathml}</{tag}>'

    return MATH.sub(replace, page_html)


def on_page_content(page_html: str, page, config, files) -> str:
    return render_math(page_html, page.file.src_path)


def on_page_markdown(markdown: str, page, config, files) -> str:
    def replace(match: re.Match) -> str:
        kind, arg = match.group(1), match.group(2)
        if kind == "module" and arg:
            return module_summary(arg)
        if kind == "docstring" and arg:
            return docstring(arg)
        if kind == "task-presets" and arg:
            return task_presets(arg)
        if kind not in GENERATORS or arg:
            raise ValueError(f"{page.file.src_path}: unknown generated block {match.group(0)}")
        return GENERATORS[kind]()

    return MARKER.sub(replace, markdown)
