"""The command lines fail fast and help: every option of defcorn-train, -eval, -demo and -datagen has help;
each tool and command has its own description, whose examples parse and need nothing a fresh clone lacks;
mistakes exit with status 2 and one error line, without a traceback, before JAX, torch or open_clip load."""
import argparse
import json
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from defcorn_agent import cli, demo
from defcorn_env.datagen import cli as datagen_cli
from defcorn_env.render import MAX_VIEWS, MIN_VIEWS
from defcorn_env.scenes import MAX_OBJECTS

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("jax", "torch", "open_clip", "flax")
PARSERS = {"defcorn-train": cli.train_parser, "defcorn-eval": cli.eval_parser, "defcorn-demo": demo.build_parser,
           "defcorn-datagen": datagen_cli.build_parser}
MAINS = {"defcorn-train": cli.train_main, "defcorn-eval": cli.eval_main, "defcorn-demo": demo.main,
         "defcorn-datagen": datagen_cli.main}
INPUTS = ("weights", "oricorn_weights", "estimator", "init_weights", "segmenter", "clip", "data", "eval_data",
          "folder")  # options naming something that must exist already
OUTPUTS = ("out", "workdir", "export")  # ... and what a command makes


@pytest.fixture(scope="module")
def parsers():
    """Every tool's parser with the options of all its commands (building them imports JAX, loads no model)."""
    return {name: build() for name, build in PARSERS.items()}


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    return next((a.choices for a in parser._actions if isinstance(a, argparse._SubParsersAction)), {})


def _all_parsers(parsers) -> dict[str, argparse.ArgumentParser]:
    """{prog: parser} of every tool and every command."""
    return {p.prog: p for tool in parsers.values() for p in (tool, *_subparsers(tool).values())}


def _examples(text: str) -> list[list[str]]:
    """The example command lines of a help text, as argv lists (comments dropped)."""
    return [shlex.split(line, comments=True) for line in text.splitlines() if line.startswith("  defcorn-")]


@pytest.mark.parametrize("tool", sorted(PARSERS))
def test_every_option_of_every_command_has_help(parsers, tool):
    for prog, parser in _all_parsers({tool: parsers[tool]}).items():
        missing = [a.option_strings or a.dest for a in parser._actions if not a.help or a.help == argparse.SUPPRESS]
        assert not missing, f"{prog}: options without help: {missing}"


@pytest.mark.parametrize("tool", sorted(PARSERS))
def test_help_of_the_tool_and_of_each_command_exits_0(parsers, tool, capsys):
    for argv in [["--help"]] + [[name, "--help"] for name in _subparsers(parsers[tool])]:
        with pytest.raises(SystemExit) as exit_:
            MAINS[tool](argv)
        out = capsys.readouterr().out
        assert exit_.value.code == 0 and out.startswith("usage: "), argv
        assert "``" not in out and "runs/def/weights" not in out, argv  # no reST markup, no run a clone lacks


def test_each_tool_and_command_has_its_own_description(parsers):
    progs = _all_parsers(parsers)
    descriptions = [p.description for p in progs.values()]
    assert all(descriptions) and len(set(descriptions)) == len(descriptions)
    for prog, parser in progs.items():
        tool = prog.split()[0]
        examples = _examples(parser.description)
        assert examples, f"{prog} shows no example"
        assert any(argv[0] == tool for argv in examples), prog
        assert all(argv[0] in (tool, "defcorn-datagen") for argv in examples), prog  # no other tool's examples
        if " " in prog:  # a command's examples are of that command, beside the data they need
            command = prog.split()[1]
            assert any(argv[1] == command for argv in examples if argv[0] == tool), prog
            assert all(argv[1] == command or argv[0] == "defcorn-datagen" for argv in examples), prog


def test_examples_parse_and_need_nothing_a_fresh_clone_lacks(parsers):
    for prog, parser in _all_parsers(parsers).items():
        made: set[Path] = set()
        for argv in _examples(parser.description):
            args = parsers[argv[0]].parse_args(argv[1:])  # argparse exits 2 on an example that does not parse
            options = vars(args)
            made_here = {Path(options[k]) for k in OUTPUTS
                         if options.get(k) and not (k == "workdir" and options.get("export"))}
            if options.get("render"):
                made_here |= {Path(options[k]) for k in ("data", "eval_data") if options.get(k)}
            needs = [Path(options[k]) for k in INPUTS if options.get(k) and Path(options[k]) not in made_here]
            if options.get("export"):
                needs.append(Path(options["workdir"]))
            for path in needs:
                shipped = path.parts[0] == "assets" and (REPO / path).exists()
                assert shipped or path in made, f"{prog}: {shlex.join(argv)} needs {path}, which no earlier example makes"
            made |= made_here


def test_the_demos_constants_are_the_agents():
    """The demo checks options with the agent's vocabulary and a copy of the perception methods (that module imports JAX)."""
    from defcorn_agent.perception import METHODS
    from defcorn_env import objects

    from defcorn_agent.agent import AgentConfig

    assert demo.PERCEPTION_METHODS == METHODS
    assert demo.VOCABULARY == AgentConfig().vocabulary == tuple(objects.CATEGORIES) + tuple(objects.COLOURS) + tuple(objects.MATERIALS)


_PROBE = """
import contextlib, importlib, io, json, sys
results = []
for target, argv in json.loads(sys.argv[1]):
    module, function = target.split(":")
    main, err = getattr(importlib.import_module(module), function), io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            main(argv)
        code = 0
    except SystemExit as exit_:
        code = exit_.code
    results.append({"code": code, "stderr": err.getvalue()})
print(json.dumps({"results": results, "heavy": [m for m in %r if m in sys.modules]}))
""" % (HEAVY,)

DEMO_MISTAKES = {
    "--views 9": f"argument --views: must lie in {MIN_VIEWS}..{MAX_VIEWS}, got 9",
    "--objects 0": f"argument --objects: must lie in 1..{MAX_OBJECTS}, got 0",
    "--scene moon": "argument --scene: invalid choice: 'moon'",
    "--command ''": "--command: cannot parse command '': empty command",
    "--command 'Fetch the purple elephant.'": "names 'elephant', which the grounding model does not know",
    "--views 3 --size 4 4": "argument --size: must be >= 8, got 4",
    "--threshold 2": "argument --threshold: must be <= 1, got 2",
    "--command 'Fetch the can.' --template give": "not allowed with argument --command",
}
CLI_MISTAKES = {
    ("defcorn_agent.cli:eval_main", "pickplace --views 9"): f"must lie in {MIN_VIEWS}..{MAX_VIEWS}, got 9",
    ("defcorn_agent.cli:eval_main", "pickplace --episodes 0"): "argument --episodes: must be >= 1, got 0",
    ("defcorn_agent.cli:eval_main", "oricorn --pairs -3"): "argument --pairs: must be >= 1, got -3",
    ("defcorn_agent.cli:eval_main", "nothing"): "invalid choice: 'nothing'",
    ("defcorn_agent.cli:train_main", "oricorn --workdir w --minutes 0"): "argument --minutes: must be > 0, got 0",
    ("defcorn_agent.cli:train_main", "segmentation --workdir w"): "--data is required (unless --export)",
    ("defcorn_agent.cli:train_main", "oricorn --workdir w --num-processes 2 --process-id 2"): "--process-id",
}


def _one_error_line(stderr: str, prog: str, message: str) -> None:
    assert "Traceback" not in stderr, stderr
    errors = [line for line in stderr.splitlines() if "error:" in line]
    assert len(errors) == 1 and errors[0] == stderr.splitlines()[-1], stderr
    assert errors[0].startswith(f"{prog}: error: ") and message in errors[0], (message, stderr)


def test_mistakes_exit_2_with_one_line_before_any_heavy_import():
    cases = [("defcorn_agent.demo:main", shlex.split(argv)) for argv in DEMO_MISTAKES]
    cases += [(target, shlex.split(argv)) for target, argv in CLI_MISTAKES]
    out = subprocess.run([sys.executable, "-c", _PROBE, json.dumps(cases)], capture_output=True, text=True,
                         timeout=300, cwd=REPO)
    assert out.returncode == 0, out.stderr
    probe = json.loads(out.stdout)
    assert probe["heavy"] == [], f"the checks imported {probe['heavy']}"
    messages = list(DEMO_MISTAKES.values()) + list(CLI_MISTAKES.values())
    for (target, argv), message, result in zip(cases, messages, probe["results"]):
        tool = {"demo:main": "defcorn-demo", "cli:eval_main": "defcorn-eval", "cli:train_main": "defcorn-train"}
        prog = next(v for k, v in tool.items() if target.endswith(k))
        prog = prog if prog == "defcorn-demo" or argv[0] == "nothing" else f"{prog} {argv[0]}"
        assert result["code"] == 2, (argv, result)
        _one_error_line(result["stderr"], prog, message)


@pytest.mark.parametrize("argv, message", [(["--views", "9"], "must lie in"),
                                           (["--command", "Fetch the purple elephant."], "does not know")])
def test_the_entry_point_exits_2_without_a_traceback(argv, message):
    """The process itself: argparse's exit and the one after parsing (UsageExit) both give status 2."""
    out = subprocess.run([sys.executable, "-m", "defcorn_agent.demo", *argv], capture_output=True, text=True,
                         timeout=300, cwd=REPO)
    assert out.returncode == 2 and out.stdout == ""
    _one_error_line(out.stderr, "defcorn-demo", message)


def test_typed_errors_after_parsing_are_one_line_and_bugs_keep_their_traceback(capsys):
    def missing_weights(args):
        raise cli.DefcornAgentError("no weights in nowhere/")

    def bug(args):
        raise KeyError("a bug")

    for handler, raised in ((missing_weights, SystemExit), (bug, KeyError)):
        command = cli.Command("h", "d", lambda p: None, handler)
        with pytest.raises(raised) as info:
            cli._run("defcorn-x", "d", {"c": command}, ["c"])
        if raised is SystemExit:
            assert info.value.code == 2 and str(info.value) == "no weights in nowhere/"
            assert capsys.readouterr().err == "defcorn-x c: error: no weights in nowhere/\n"
