"""mkdocs hooks (``hooks:`` in mkdocs.yml; run in-process, nothing is downloaded).

* ``index.md`` is ``README.md`` and ``changelog.md`` is ``CHANGELOG.md``: their ``docs/...``
  links are rewritten relative to the docs folder, so neither file has a second copy.
* The docstrings use Sphinx roles (``:class:`~lsdtorch.StablePolicy```), which Markdown
  leaves as text; they become cross-references (mkdocs-autorefs resolves them, and one that
  names nothing on the site stays plain code, without a warning).
"""

from __future__ import annotations

import ast
import functools
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCES = {"index.md": "README.md", "changelog.md": "CHANGELOG.md"}
LAYERS = (
    "models", "learn", "check", "datasets", "obstacles", "robot", "sim", "baselines",
    "exceptions",
)  # fmt: skip
_ROLE = re.compile(
    r":(?:py:)?(?:class|func|meth|attr|mod|data|exc|obj|const):\s*<code>(~?)([\w.]+)(\(\))?</code>"
)


def on_page_markdown(markdown, page, config, files):  # noqa: ARG001 (mkdocs signature)
    source = SOURCES.get(page.file.src_uri)
    if source is None:
        return markdown
    text = (ROOT / source).read_text(encoding="utf-8")
    return re.sub(r"\]\(docs/", "](", text)


# a function that shares its name with its submodule is documented under the module's path
SHADOWED = {
    "lsdtorch.learn.fit": "lsdtorch.learn.fit.fit",
    "lsdtorch.models.stabilize": "lsdtorch.models.stabilize.stabilize",
    "lsdtorch.check.rollout": "lsdtorch.check.rollout.rollout",
}


@functools.cache
def _names(module: str) -> tuple[str, ...]:
    """Top-level names of ``module`` (its ``__all__`` if it has one), read without importing
    it (importing torch would double the build time)."""
    path = ROOT.joinpath(*module.split("."))
    path = path / "__init__.py" if path.is_dir() else path.with_suffix(".py")
    tree = ast.parse(path.read_text(encoding="utf-8"))
    names: list[str] = []
    for node in tree.body:
        if isinstance(node, ast.Assign | ast.AnnAssign):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            for t in targets:
                if isinstance(t, ast.Name) and t.id == "__all__":
                    return tuple(ast.literal_eval(node.value))
                if isinstance(t, ast.Name):
                    names.append(t.id)
        elif isinstance(node, ast.FunctionDef | ast.ClassDef):
            names.append(node.name)
        elif isinstance(node, ast.ImportFrom | ast.Import):
            names += [a.asname or a.name for a in node.names]
    return tuple(names)


@functools.cache
def _public() -> dict[str, str]:
    """Unqualified public name -> the identifier of the page that documents it."""
    names: dict[str, str] = {}
    for layer in LAYERS:
        for name in _names(f"lsdtorch.{layer}"):
            names.setdefault(name, f"lsdtorch.{layer}.{name}")
    return names


def _page_module(page) -> str | None:
    """``api/bench.md`` -> ``lsdtorch.bench`` (the module whose docstrings the page shows)."""
    uri = page.file.src_uri
    if not (uri.startswith("api/") and uri.endswith(".md")) or uri == "api/index.md":
        return None
    name = uri[len("api/") : -len(".md")]
    return "lsdtorch.experiments.pick_place" if name == "experiments" else f"lsdtorch.{name}"


def _identifier(target: str, page_module: str | None) -> str:
    return SHADOWED.get(resolved := _resolve(target, page_module), resolved)


def _resolve(target: str, page_module: str | None) -> str:
    parts = target.split(".")
    public = _public()
    if parts[0] == "lsdtorch":
        if len(parts) > 1 and parts[1] not in LAYERS and parts[1] in public:
            return ".".join([public[parts[1]], *parts[2:]])  # lsdtorch.fit -> lsdtorch.learn.fit
        return target
    if parts[0] in public:  # StablePolicy, StablePolicy.energy_grad
        return ".".join([public[parts[0]], *parts[1:]])
    if page_module is not None:  # a name of the module on this page
        if parts[0] in _names(page_module):
            return f"{page_module}.{target}"
    return target


def _cross_reference(match: re.Match, page_module: str | None) -> str:
    short, target, call = match.group(1), match.group(2), match.group(3) or ""
    shown = target.rsplit(".", 1)[-1] if short else target
    return (
        f'<autoref identifier="{_identifier(target, page_module)}" optional>'
        f"<code>{shown}{call}</code></autoref>"
    )


def on_page_content(html, page, config, files):  # noqa: ARG001 (mkdocs signature)
    module = _page_module(page)
    return _ROLE.sub(lambda m: _cross_reference(m, module), html)
