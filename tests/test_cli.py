import pytest

from flowdec import cli


def test_every_command_module_imports_and_declares_its_arguments():
    import argparse
    import importlib

    for name, (module_name, _help) in cli.COMMANDS.items():
        module = importlib.import_module(module_name)
        parser = argparse.ArgumentParser(prog=f"flowdec {name}")
        module.add_arguments(parser)
        assert callable(module.run), name


def test_no_command_prints_help(capsys):
    assert cli.main([]) == 2
    assert "COMMAND" in capsys.readouterr().out


def test_unknown_command_is_an_argparse_error():
    with pytest.raises(SystemExit):
        cli.main(["no-such-command"])
