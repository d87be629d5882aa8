"""The commands the README and docs/ quote: every ``examples/<stage>.py`` command composes with its hydra config,
and every config override quoted elsewhere (inline code, ``benchmarks/scores.py --teacher-args`` and friends) names
a key the stage configs have. A renamed key then fails here instead of in a user's shell."""

import re

import pytest
from helpers import CONFIG_DIR, ROOT, compose
from omegaconf import OmegaConf

PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
STAGES = ("train_teacher", "distill", "evaluate", "quickstart")
GROUPS = {p.name for p in CONFIG_DIR.iterdir() if p.is_dir()}  # env, logger, planner
OVERRIDE = re.compile(r"^\+{0,2}[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)+=\S*$")  # dotted: a.b=...
MISSING = object()


def commands(text):
    """``(line, tokens)`` of every shell line in the fenced blocks of a page, continuations joined, comments cut."""
    for block in re.findall(r"```[a-z]*\n(.*?)```", text, flags=re.S):
        for line in block.replace("\\\n", " ").splitlines():
            line = re.split(r"\s#|\s&&\s|\s\|\s|\s>\s|;", line)[0]
            yield line.strip(), [t.strip("'\"") for t in line.split()]


def config_comments(path):
    """The commands quoted in a config file's comments, as one fenced block."""
    lines = [c.split("#", 1)[1] for c in path.read_text().splitlines() if "#" in c and "examples/" in c]
    return "```\n" + "\n".join(lines) + "\n```"


def example_commands():
    """``(page, line, config name, overrides)`` of every ``python examples/<stage>.py`` command of the pages and
    of the config files' comments."""
    sources = [(p.name, p.read_text()) for p in PAGES]
    sources += [(p.name, config_comments(p)) for p in sorted(CONFIG_DIR.rglob("*.yaml"))]
    for page, text in sources:
        for line, tokens in commands(text):
            for i, token in enumerate(tokens):
                match = re.fullmatch(r"examples/(\w+)\.py", token)
                if not match or match.group(1) not in STAGES:
                    continue
                args = tokens[i + 1 :]
                name = args[args.index("--config-name") + 1] if "--config-name" in args else match.group(1)
                overrides = [a for a in args if "=" in a and not a.startswith("-")]
                yield pytest.param(page, line, name, overrides, id=f"{page}:{name}:{len(overrides)}")


def quoted_overrides():
    """``(page, override)`` of the dotted overrides quoted in inline code or after ``--*-args`` in a command."""
    for page in PAGES:
        text = page.read_text()
        for span in re.findall(r"(?<!`)`([^`\n]+)`(?!`)", re.sub(r"```.*?```", "", text, flags=re.S)):
            for token in span.split():
                if OVERRIDE.match(token.strip("'\"")):
                    yield page.name, token.strip("'\"")
        for _, tokens in commands(text):
            for i, token in enumerate(tokens):
                if token in ("--teacher-args", "--distill-args", "--eval-args"):
                    for arg in tokens[i + 1 :]:
                        if arg.startswith("--"):
                            break
                        yield page.name, arg


def runnable(override):
    """The override with a placeholder value (``<...>``, ``...``, ``X``-style paths stay) made parseable."""
    key, _, value = override.partition("=")
    if key.lstrip("+") in GROUPS:
        return override
    if re.search(r"[<>']|\.\.\.|\$", value) or not value:
        return f"{key}=null"
    return override


def test_pages_quote_commands():
    """The collectors find what the pages hold (a parser that finds nothing would pass every test below)."""
    names = {p.values[2] for p in example_commands()}
    assert {"train_teacher", "distill", "evaluate"} <= names
    assert len(list(quoted_overrides())) > 10


@pytest.mark.parametrize("page, line, name, overrides", list(example_commands()))
def test_example_command_composes(page, line, name, overrides):
    try:
        compose(name, [runnable(o) for o in overrides])
    except Exception as err:  # hydra's errors name the key
        pytest.fail(f"{page}: `{line}` does not compose with examples/config/{name}.yaml: {err}")


@pytest.fixture(scope="module")
def stage_configs():
    """Every stage config, with each planner, as plain containers (interpolations left unresolved)."""
    names = [p.stem for p in CONFIG_DIR.glob("*.yaml")]
    configs = [compose(n, []) for n in names]
    configs += [compose(n, ["planner=dd"]) for n in names if n.startswith("evaluate")]
    return [OmegaConf.create(OmegaConf.to_container(c, resolve=False)) for c in configs]


def test_quoted_overrides_name_config_keys(stage_configs):
    unknown = sorted(
        {
            (page, override)
            for page, override in quoted_overrides()
            if "=" in override
            and not override.startswith("+")  # appends a key
            and not any(
                OmegaConf.select(c, override.partition("=")[0].lstrip("+"), default=MISSING) is not MISSING
                for c in stage_configs
            )
        }
    )
    assert not unknown, f"overrides quoted in the docs name keys no stage config has: {unknown}"
