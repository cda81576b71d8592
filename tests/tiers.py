"""The test tiers' shared helper. Not a test module: pytest collects nothing here."""
import pytest


def diagonal_cases(cases, commands):
    """(case, command) parameters for a table of input classes × commands: the fast tier runs each class and
    each command at least once (the diagonal, wrapping the shorter list), the slow tier the whole product."""
    cases, commands = list(cases), list(commands)
    fast = {(cases[i % len(cases)], commands[i % len(commands)]) for i in range(max(len(cases), len(commands)))}
    return [pytest.param(case, command, id=f"{case}-{command}",
                         marks=() if (case, command) in fast else pytest.mark.slow)
            for case in cases for command in commands]
