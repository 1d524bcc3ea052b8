"""Say why the compose tests were skipped, whatever -r flags pytest ran with: a skip
that nobody sees reads like a pass."""
from __future__ import annotations


def pytest_terminal_summary(terminalreporter) -> None:
    reasons = set()
    for report in terminalreporter.stats.get("skipped", []):
        if report.nodeid.startswith("tests/compose/") and isinstance(report.longrepr, tuple):
            reasons.add(report.longrepr[2].removeprefix("Skipped: "))
    for reason in sorted(reasons):
        terminalreporter.write_line(f"tests/compose skipped: {reason}", yellow=True)
