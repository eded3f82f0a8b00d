"""The parser builds only the options of the command run: `rfe --help` starts at once."""

from __future__ import annotations

import subprocess
import sys

import pytest

from rfe_pyro.cli import COMMANDS, build_parser, main


def _modules_after(argv: list[str]) -> set[str]:
    """The modules imported by ``rfe ARGV`` in a fresh process (argparse exits 0 on --help)."""
    code = (f"import sys\nfrom rfe_pyro.cli import main\ntry:\n    main({argv!r})\n"
            "except SystemExit:\n    pass\nprint(' '.join(sorted(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    return set(out.split("\n")[-2].split())


def test_rfe_help_imports_neither_torch_nor_arviz() -> None:
    loaded = _modules_after(["--help"])
    assert "argparse" in loaded and "rfe_pyro.cli" in loaded  # the check sees imports
    assert not {"torch", "pyro", "arviz", "scipy"} & loaded


def test_a_commands_help_imports_what_its_options_need_and_no_more() -> None:
    loaded = _modules_after(["train", "--help"])
    assert "pyro" in loaded  # the registry's parts, named in --prior's help
    assert "arviz" not in loaded  # only `rfe reference`'s defaults need it


def test_every_command_is_listed_and_parses_as_with_the_whole_parser(capsys) -> None:
    with pytest.raises(SystemExit):
        main(["--help"])
    listing = capsys.readouterr().out
    assert all(name in listing and line.split()[0] in listing
               for name, line in COMMANDS.items())
    argv = ["train", "data", "--steps", "30", "--guide-start", "built"]
    assert vars(build_parser("train").parse_args(argv)) == vars(build_parser().parse_args(argv))


def test_an_unknown_command_is_refused_with_every_name(capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["trian"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "invalid choice: 'trian'" in err and all(f"'{n}'" in err for n in COMMANDS)
