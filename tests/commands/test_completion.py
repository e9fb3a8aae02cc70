"""`focus-rs completion SHELL`: scripts for bash, zsh and fish that know every command and its flags."""

import shutil
import subprocess

import pytest

from focus_rs.cli import COMMAND_MODULES, UsageError, main


def _script(shell: str, capsys) -> str:
    assert main(["completion", shell]) == 0
    return capsys.readouterr().out


@pytest.fixture(scope="module")
def bash_script(tmp_path_factory) -> str:
    path = tmp_path_factory.mktemp("completion") / "focus-rs.bash"
    assert main(["completion", "bash", "--out", str(path)]) == 0
    return str(path)


def _bash_complete(script: str, words: list[str]) -> list[str]:
    """What bash offers after `words` (the last one being completed), through the script's own function."""
    quoted = " ".join(f"'{w}'" for w in words)
    code = (
        f"source '{script}'; COMP_WORDS=({quoted}); COMP_CWORD=$((${{#COMP_WORDS[@]}}-1)); "
        'COMP_LINE="${COMP_WORDS[*]}"; COMP_POINT=${#COMP_LINE}; _tyro_focus_rs; printf "%s\\n" "${COMPREPLY[@]}"'
    )
    out = subprocess.run(["bash", "-c", code], capture_output=True, text=True, check=True)
    return out.stdout.split()


@pytest.mark.parametrize("shell", ["bash", "zsh", "fish"])
def test_the_script_names_every_command_and_nested_action(shell, capsys):
    script = _script(shell, capsys)
    assert "focus-rs" in script
    for name in COMMAND_MODULES:
        assert f"'{name}'" in script, name
    for action in ("make", "list", "info", "plot", "run", "report", "verify"):
        assert f"'{action}'" in script, action
    for flag in ("--mopo.epochs", "--sac.batch-size", "--kernel-width", "--overwrite", "--only-stale", "--reps"):
        assert f"'{flag}'" in script, flag


@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_bash_completes_commands_actions_flags_and_choices(bash_script):
    assert set(_bash_complete(bash_script, ["focus-rs", ""])) >= set(COMMAND_MODULES)
    assert _bash_complete(bash_script, ["focus-rs", "da"]) == ["dataset"]
    assert _bash_complete(bash_script, ["focus-rs", "dataset", "m"]) == ["make"]
    assert _bash_complete(bash_script, ["focus-rs", "train", "--mopo.ep"]) == ["--mopo.epochs"]
    assert _bash_complete(bash_script, ["focus-rs", "train", "--algo", ""]) == ["focus", "mopo"]
    assert sorted(_bash_complete(bash_script, ["focus-rs", "experiment", "r"])) == ["report", "run"]
    assert _bash_complete(bash_script, ["focus-rs", "experiment", "run", "--back"]) == ["--backend"]
    assert _bash_complete(bash_script, ["focus-rs", "experiment", "run", "--backend", ""]) == ["local", "ray"]
    assert _bash_complete(bash_script, ["focus-rs", "experiment", "verify", "--ce"]) == ["--cells"]
    assert _bash_complete(bash_script, ["focus-rs", "discover", "--large-n", "b"]) == ["block"]


def test_an_unknown_shell_is_refused_naming_the_choices(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["completion", "tcsh"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "tcsh" in err and "'bash', 'zsh'" in err


def test_a_tyro_that_cannot_write_completions_is_a_user_error_naming_the_fix(monkeypatch, capsys):
    import tyro

    def old_tyro(*args, **kwargs):
        raise ImportError("No module named 'shtab'")

    monkeypatch.setattr(tyro, "cli", old_tyro)
    from focus_rs.commands.completion import CompletionConfig, execute

    with pytest.raises(UsageError, match=r"tyro>=1\.0"):
        execute(CompletionConfig(shell="bash"))


def test_a_command_without_a_generated_config_is_refused_naming_its_module(monkeypatch):
    import types

    import focus_rs.commands.completion as completion

    monkeypatch.setattr(completion, "COMMAND_MODULES", ("demo", "handwritten"))
    real = completion.load_command_module
    monkeypatch.setattr(
        completion,
        "load_command_module",
        lambda name: types.ModuleType(name) if name == "handwritten" else real(name),
    )
    with pytest.raises(TypeError, match=r"focus_rs\.commands\.handwritten defines no GeneratedCommand"):
        completion.command_tree()
