"""The docs name only what exists: every code name README.md and docs/ place in cimorl is checked.

A doc page goes stale when a function is renamed or a file moves; this test reads every inline
code span (`` `name` ``) outside fenced blocks and checks those that claim to live in the repo:

* a repository path (``cimorl/envs/resource.py``, ``tests/...``, ``cimorl/conf/env/``) exists;
* a bare Python file name (``ppo.py``) is the name of some ``.py`` file of the repo;
* a dotted path from the package (``cimorl.modules.OpinionDynamicsWeights``) resolves: the longest
  module prefix is a file of ``cimorl/``, the next name is bound at its top level (defined or
  imported there, which is what an import needs), and further names are members of that class;
* a CamelCase name (``ParetoArchive``, ``MOMPPI._plan``) is a class, function or constant defined
  somewhere in ``cimorl/`` and its attributes are members of it (its methods, class attributes,
  ``self.x`` assignments, or those of its bases defined in cimorl);
* a private name (``_clipped_surrogate``) and anything written as a call (``collector_kwargs()``,
  ``make_modules(...)``) is defined somewhere in ``cimorl/``;
* a config key of a ``cimorl-train`` group (``algo.expert.kind``, ``model.conditioning``) is a key
  of some YAML under ``cimorl/conf`` or a field of a config schema (``env.x`` may also be an
  attribute of an env object, ``env.generator``).

Links (``[text](target)``) must stay inside the repository and reach an existing file, and a
``#anchor`` a heading of the page it names; a code span that starts with ``../`` points outside.

Everything else is left alone: bare words (``hypervolume``), tensor keys (``expert_loc``), shell
commands, output files (``metrics.json``), symbols of the paper (``W_A``, ``So_Xi``), protocol
names in capitals (``COMMAND_ACK``), and the third-party names in :data:`EXTERNAL`. Names are
looked up in the sources with :mod:`ast` (nothing is imported), anywhere in the package, so that a
class moving between files keeps its bare name valid.
"""

from __future__ import annotations

import ast
import builtins
import re
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "cimorl"
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]

#: third-party names the docs use as CamelCase or as calls (TorchRL, tensordict, torch, gymnasium,
#: PettingZoo, matplotlib, the standard library); their attributes are not checked
EXTERNAL = frozenset(
    {
        # TorchRL
        "ClipPPOLoss",
        "Collector",
        "DistributedCollector",
        "EGreedyModule",
        "EnvBase",
        "GAE",
        "HardUpdate",
        "InitTracker",
        "Logger",
        "LossModule",
        "MultiAgentMLP",
        "MultiSyncCollector",
        "MultiAsyncCollector",
        "NormalizeReward",
        "PettingZooWrapper",
        "QMixer",
        "QMixerLoss",
        "QValueModule",
        "RayCollector",
        "SoftUpdate",
        "TensorDictPrimer",
        "Transform",
        "ValueEstimatorBase",
        "ValueEstimators",
        "WandbLogger",
        "Bounded",
        "CSVLogger",
        "TensorDictReplayBuffer",
        "convert_to_functional",
        "get_dist",
        "check_env_specs",
        "step_and_maybe_reset",
        "step_mdp",
        # tensordict
        "TensorDict",
        "TensorDictModule",
        "TensorDictModuleBase",
        # torch, gymnasium / PettingZoo, matplotlib, the standard library
        "Parameter",
        "Categorical",
        "Box",
        "Dict",
        "MultiBinary",
        "ParallelEnv",
        "parallel_api_test",
        "FigureCanvasAgg",
        "KMeans",
        "Path",
        # MOMAland's wrappers (the keep_inactive face is tested with them)
        "CentraliseAgent",
        "RecordEpisodeStatistics",
        # methods of torch.nn.Module / TensorDict / EnvBase the docs call
        "buffers",
        "clone",
        "load_state_dict",
        "named_modules",
        "reset",
        "state_dict",
        "step",
        "to",
        "_apply",
        "_modules",
    }
)
#: third-party packages: a dotted name or a call that starts with one is theirs
EXTERNAL_PACKAGES = frozenset(
    {
        "torch",
        "torchrl",
        "tensordict",
        "np",
        "numpy",
        "moocore",
        "matplotlib",
        "sklearn",
        "hydra",
        "wandb",
        "optuna",
        "momaland",
    }
)
#: names that look like code but are not Python names of cimorl: Hydra's hidden group of config
#: schemas, symbols of the paper's Alg. 1 (``Expand(n)``, ``Tree``) and of its equations (``Xi``)
NOT_CODE = frozenset({"_schema", "Expand", "Tree", "Xi"})

#: the config groups of ``cimorl-train`` (and ``cimorl-deploy``'s ``expert``): ``algo.gamma`` names a key
CONFIG_GROUPS = frozenset({"algo", "env", "experiment", "expert", "logger", "model"})
#: config keys whose values are free-form mappings (their keys are options of what they build)
FREE_FORM_KEYS = frozenset({"options", "kwargs", "weights"})

_FENCE = re.compile(r"^\s*(```|~~~).*?^\s*\1\s*$", re.MULTILINE | re.DOTALL)
_LINK = re.compile(r"\]\(([^)\s]+)\)")
_HEADING = re.compile(r"^#{1,6}\s+(.+?)\s*#*\s*$", re.MULTILINE)
_SPAN = re.compile(r"(?<!`)`([^`\n]+)`(?!`)")
_DOTTED = re.compile(r"[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*")
_CALL = re.compile(rf"({_DOTTED.pattern})\(.*\)")
_REPO_PATH = re.compile(r"(?:cimorl|tests|benchmarks|examples|docs|\.ci)(?:/[\w.\-]+)*/?")
_CAMEL = re.compile(r"[A-Z][A-Za-z0-9]*")
#: a function name in code (``make_modules``), unlike a symbol of a formula (``sqrt``, ``L_w``)
_SNAKE = re.compile(r"_?[a-z][a-z0-9]*(?:_[a-z0-9]+)+")
_FILE_SUFFIXES = {"cff", "csv", "json", "jsonl", "md", "png", "pt", "toml", "txt", "yaml", "yml"}


@dataclass
class _ClassInfo:
    bases: list[str] = field(default_factory=list)
    members: set[str] = field(default_factory=set)


@dataclass
class SourceIndex:
    """What ``cimorl/`` defines, read with :mod:`ast`.

    Attributes:
        modules: dotted module name -> names bound at its top level (definitions and imports).
        classes: class name -> one :class:`_ClassInfo` per class of that name.
        defined: every name defined anywhere (classes, functions, assignments, ``self.x``).
        config_keys: every key of the YAML files under ``cimorl/conf`` (at any depth) and every
            field of the package's config schemas (dataclasses named ``*Config``).
        py_files: base names of the repository's ``.py`` files.
    """

    modules: dict[str, set[str]] = field(default_factory=dict)
    classes: dict[str, list[_ClassInfo]] = field(default_factory=dict)
    defined: set[str] = field(default_factory=set)
    config_keys: set[str] = field(default_factory=set)
    py_files: set[str] = field(default_factory=set)

    @classmethod
    def build(cls, root: Path = ROOT) -> SourceIndex:
        """Index the package under ``root / "cimorl"`` and the ``.py`` files under ``root``."""
        index = cls()
        for path in sorted((root / "cimorl").rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            index._add_module(name, ast.parse(path.read_text(), filename=str(path)))
        for path in sorted((root / "cimorl" / "conf").rglob("*.yaml")):
            index.config_keys |= _yaml_keys(yaml.safe_load(path.read_text()))
        index.py_files = {
            p.name
            for folder in ("cimorl", "tests", "benchmarks", "examples")
            for p in (root / folder).rglob("*.py")
        }
        return index

    def _add_module(self, name: str, tree: ast.Module) -> None:
        self.modules[name] = _bound_names(tree.body)
        for node in ast.walk(tree):
            if isinstance(node, (ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
                self.defined.add(node.name)
            elif isinstance(node, (ast.Name, ast.Attribute)) and isinstance(node.ctx, ast.Store):
                self.defined.add(node.id if isinstance(node, ast.Name) else node.attr)
            if isinstance(node, ast.ClassDef):
                self.classes.setdefault(node.name, []).append(_class_info(node))
                dataclass = any(_base_name(d) == "dataclass" for d in node.decorator_list)
                if dataclass and node.name.endswith("Config"):
                    self.config_keys.update(
                        s.target.id
                        for s in node.body
                        if isinstance(s, ast.AnnAssign) and isinstance(s.target, ast.Name)
                    )

    def has_member(self, class_name: str, member: str, _seen: frozenset[str] = frozenset()) -> bool:
        """Whether some cimorl class ``class_name`` (or one of its cimorl bases) has ``member``."""
        for info in self.classes.get(class_name, []):
            if member in info.members:
                return True
            for base in info.bases:
                if base in self.classes and base not in _seen:
                    if self.has_member(base, member, _seen | {class_name}):
                        return True
        return False


def _bound_names(body: list[ast.stmt]) -> set[str]:
    names: set[str] = set()
    for node in body:
        if isinstance(node, (ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            names.add(node.name)
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names.update((a.asname or a.name).split(".")[0] for a in node.names)
        elif isinstance(node, (ast.Assign, ast.AnnAssign, ast.AugAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            for target in targets:
                names.update(n.id for n in ast.walk(target) if isinstance(n, ast.Name))
        elif isinstance(node, (ast.If, ast.Try)):
            names |= _bound_names(node.body)
            for handler in getattr(node, "handlers", []):
                names |= _bound_names(handler.body)
            names |= _bound_names(node.orelse)
    return names


def _yaml_keys(data: object) -> set[str]:
    if isinstance(data, dict):
        keys = {str(k) for k in data}
        for value in data.values():
            keys |= _yaml_keys(value)
        return keys
    if isinstance(data, list):
        return set().union(*map(_yaml_keys, data)) if data else set()
    return set()


def _class_info(node: ast.ClassDef) -> _ClassInfo:
    info = _ClassInfo(bases=[_base_name(b) for b in node.bases])
    info.members = _bound_names(node.body)
    for sub in ast.walk(node):
        if isinstance(sub, ast.Attribute) and isinstance(sub.ctx, ast.Store):
            if isinstance(sub.value, ast.Name) and sub.value.id == "self":
                info.members.add(sub.attr)
    return info


def _base_name(node: ast.expr) -> str:
    if isinstance(node, ast.Call):  # @dataclass(frozen=True)
        node = node.func
    if isinstance(node, ast.Subscript):
        node = node.value
    if isinstance(node, ast.Attribute):
        return node.attr
    return node.id if isinstance(node, ast.Name) else ""


def _unfenced(text: str) -> str:
    """``text`` with fenced code blocks blanked (their line count kept)."""
    return _FENCE.sub(lambda m: "\n" * m.group(0).count("\n"), text)


def code_spans(text: str) -> list[tuple[int, str]]:
    """``(line, span)`` for every inline code span of Markdown ``text`` outside fenced blocks."""
    blanked = _unfenced(text)
    return [(blanked.count("\n", 0, m.start()) + 1, m.group(1)) for m in _SPAN.finditer(blanked)]


def anchors(text: str) -> set[str]:
    """The ``#anchors`` GitHub gives the headings of Markdown ``text``."""
    slugs = set()
    for heading in _HEADING.findall(_unfenced(text)):
        slug = re.sub(r"[^\w\- ]", "", heading.replace("`", "").lower()).replace(" ", "-")
        slugs.add(slug)
    return slugs


def link_problems(text: str, page: Path, root: Path = ROOT) -> list[str]:
    """``"line N: (target): reason"`` for every link of ``text`` (read as ``page``) that is broken."""
    problems = []
    blanked = _unfenced(text)
    for match in _LINK.finditer(blanked):
        target = match.group(1)
        if re.match(r"[a-z][a-z0-9+.-]*:", target):  # https:, mailto:
            continue
        path, _, anchor = target.partition("#")
        where = (page.parent / path).resolve()
        reason = None
        if not path:  # an anchor of this page
            reason = None if anchor in anchors(text) else f"no heading with the anchor #{anchor}"
        elif not where.is_relative_to(root.resolve()):
            reason = "points outside the repository"
        elif not where.exists():
            reason = "no such file"
        elif anchor and where.suffix == ".md" and anchor not in anchors(where.read_text()):
            reason = f"no heading with the anchor #{anchor}"
        if reason:
            line = blanked.count("\n", 0, match.start()) + 1
            problems.append(f"line {line}: ({target}): {reason}")
    return problems


def stale_reason(span: str, index: SourceIndex, root: Path = ROOT) -> str | None:
    """Why ``span`` names something the repo lacks, or ``None`` (it exists or is not a claim)."""
    span = span.strip()
    if span.startswith("../"):
        return "points outside the repository"
    if "." in span and (root / span).is_file():  # a file of the repository's root (CITATION.cff)
        return None
    if _REPO_PATH.fullmatch(span) and "/" in span:
        return None if (root / span).exists() else f"no file or folder {span!r} in the repository"
    call = _CALL.fullmatch(span)
    if call:
        span = call.group(1)
        last = span.split(".")[-1]
        # a call with arguments is code only when the callee reads as a cimorl name
        camel = _CAMEL.fullmatch(last) and last.upper() != last
        if not (_SNAKE.fullmatch(last) or camel or span.startswith("cimorl.")):
            return None
    elif span.endswith("()") and _DOTTED.fullmatch(span[:-2]):
        span, call = span[:-2], True
    if not _DOTTED.fullmatch(span):
        return None
    parts = span.split(".")
    if len(parts) == 2 and parts[1] == "py":
        return (
            None if span in index.py_files else f"no Python file named {span!r} in the repository"
        )
    if len(parts) > 1 and parts[-1] in _FILE_SUFFIXES:
        return None
    head = parts[0]
    if head == "cimorl":
        return _resolve_package_path(parts, index)
    if head in CONFIG_GROUPS and len(parts) > 1 and not call:
        return _resolve_config_key(parts, index)
    if head in EXTERNAL or head in EXTERNAL_PACKAGES or head in NOT_CODE or hasattr(builtins, head):
        return None
    if call and parts[-1] in EXTERNAL:
        return None
    if head.startswith("_") and not head.startswith("__"):
        return None if head in index.defined else f"{head!r} is defined nowhere in cimorl/"
    if _CAMEL.fullmatch(head) and (len(parts) > 1 or head.upper() != head):
        if head not in index.defined:
            return f"{head!r} is defined nowhere in cimorl/"
        return _resolve_members(head, parts[1:], index)
    if call and parts[-1] not in index.defined:
        return f"the call {parts[-1]!r} is defined nowhere in cimorl/"
    return None


def _resolve_package_path(parts: list[str], index: SourceIndex) -> str | None:
    depth = max(i for i in range(1, len(parts) + 1) if ".".join(parts[:i]) in index.modules)
    module, rest = ".".join(parts[:depth]), parts[depth:]
    if not rest:
        return None
    if rest[0] not in index.modules[module]:
        return f"{rest[0]!r} is not defined or imported in module {module!r}"
    return _resolve_members(rest[0], rest[1:], index)


def _resolve_config_key(parts: list[str], index: SourceIndex) -> str | None:
    for key in parts[1:]:
        if key in FREE_FORM_KEYS:
            return None
        # ``env.generator``: the docs also name attributes of an env object this way
        attribute = parts[0] == "env" and (key in index.defined or key in EXTERNAL)
        if key not in index.config_keys and not attribute:
            return f"no config key {key!r} in cimorl/conf or the config dataclasses"
    return None


def _resolve_members(owner: str, members: list[str], index: SourceIndex) -> str | None:
    if members and owner in index.classes:
        if not index.has_member(owner, members[0]):
            return f"class {owner!r} has no member {members[0]!r}"
        # deeper attributes belong to whatever the member holds: not followed
    return None


def check_markdown(text: str, index: SourceIndex, root: Path = ROOT) -> list[str]:
    """``"line N: `span`: reason"`` for every stale name in Markdown ``text``."""
    problems = []
    for line, span in code_spans(text):
        reason = stale_reason(span, index, root)
        if reason:
            problems.append(f"line {line}: `{span}`: {reason}")
    return problems


@pytest.fixture(scope="module")
def index() -> SourceIndex:
    return SourceIndex.build()


@pytest.mark.parametrize("page", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_name_the_docs_place_in_cimorl_exists(page: Path, index: SourceIndex) -> None:
    problems = check_markdown(page.read_text(), index)
    assert not problems, f"{page.relative_to(ROOT)} names what does not exist:\n" + "\n".join(
        problems
    )


@pytest.mark.parametrize("page", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_link_of_the_docs_stays_in_the_repository_and_arrives(page: Path) -> None:
    problems = link_problems(page.read_text(), page)
    assert not problems, f"{page.relative_to(ROOT)} has broken links:\n" + "\n".join(problems)


def test_the_link_check_flags_outside_missing_and_unanchored_targets() -> None:
    page = ROOT / "docs" / "example.md"
    text = "\n".join(
        [
            "# A heading, with `code`",
            "[out](../../elsewhere/notes.md) [gone](no_such_page.md)",
            "[bad anchor](architecture.md#no-such-section) [web](https://example.org/x)",
            "[fine](architecture.md#tensors-and-keys) [here](#a-heading-with-code) [no](#nowhere)",
            "[also fine](../cimorl/envs/resource.py) ![img](tchebycheff_front.png)",
        ]
    )
    problems = link_problems(text, page)
    assert [p.split(": ")[0] + ": " + p.split("): ")[1] for p in problems] == [
        "line 2: points outside the repository",
        "line 2: no such file",
        "line 3: no heading with the anchor #no-such-section",
        "line 4: no heading with the anchor #nowhere",
    ]
    assert anchors(text) == {"a-heading-with-code"}


def test_the_checker_flags_stale_names_and_leaves_the_rest(index: SourceIndex) -> None:
    text = "\n".join(
        [
            "The loss calls `_clipped_surrogate_gone` and `ParetoArchive.no_such_method`;",
            "see `cimorl/envs/no_such_file.py`, `cimorl.modules.NoSuchWeights`, `NoSuchClass`,",
            "`make_nothing(x, y)`, `missing_file.py`, `model.no_such_option`.",
            "Fine: `cimorl/envs/resource.py`, `cimorl.modules.OpinionDynamicsWeights`,",
            "`ParetoArchive.regret`, `make_modules(env)`, `algo.expert.kind`, `expert_loc`, `W_A`,",
            "`metrics.json`, `COMMAND_ACK`, `TensorDict.from_modules`, `cimorl-train seed=3`.",
            "```python",
            "`_ignored_in_a_fence`",
            "```",
        ]
    )
    problems = check_markdown(text, index)
    flagged = [p.split("`")[1] for p in problems]
    assert flagged == [
        "_clipped_surrogate_gone",
        "ParetoArchive.no_such_method",
        "cimorl/envs/no_such_file.py",
        "cimorl.modules.NoSuchWeights",
        "NoSuchClass",
        "make_nothing(x, y)",
        "missing_file.py",
        "model.no_such_option",
    ]
    assert problems[0].startswith("line 1: ")
    assert problems[-1].startswith("line 3: ")
    assert stale_reason("../outside/notes.md", index) == "points outside the repository"


def test_a_name_bound_in_another_module_is_not_importable_from_this_one(
    index: SourceIndex,
) -> None:
    # OpinionDynamicsWeights is defined in the package, but cimorl.envs does not provide it
    assert stale_reason("cimorl.envs.OpinionDynamicsWeights", index) is not None
    assert stale_reason("OpinionDynamicsWeights", index) is None


def test_the_citation_file_and_the_readme_cite_the_same_paper() -> None:
    cff = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    assert cff["cff-version"] == "1.2.0"
    assert {"message", "title", "authors", "type"} <= set(cff)
    paper = cff["preferred-citation"]
    readme = (ROOT / "README.md").read_text()
    bibtex = re.search(r"```bibtex\n(.*?)```", readme, re.DOTALL)
    assert bibtex, "README.md has no ```bibtex block (section Citing)"
    title = re.search(r"title\s*=\s*\{(.*?)\},", bibtex.group(1)).group(1)
    assert paper["title"] == title
    families = [a["family-names"] for a in paper["authors"]]
    assert all(name in bibtex.group(1) for name in families), families


def test_every_doc_page_the_sources_point_to_exists() -> None:
    """Docstrings, comments and configs that send the reader to ``docs/...`` name real files."""
    missing = []
    for folder in ("cimorl", "benchmarks", "examples"):
        for path in sorted((ROOT / folder).rglob("*")):
            if path.suffix not in {".py", ".yaml"}:
                continue
            for match in re.finditer(r"docs/[\w./-]*\w", path.read_text()):
                if not (ROOT / match.group(0)).exists():
                    missing.append(f"{path.relative_to(ROOT)}: {match.group(0)}")
    assert not missing, "pointers to doc pages that do not exist:\n" + "\n".join(missing)
