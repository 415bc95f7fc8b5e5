"""The console: the command's lines on the terminal, what libraries write in the log file."""
from __future__ import annotations

import os
import subprocess
import sys


def test_library_output_goes_to_the_log_and_our_lines_to_the_terminal(tmp_path):
    script = f"""
import os, sys, warnings
from tacpromp_app.console import Console
with Console({str(tmp_path / 'run.log')!r}) as con:
    con.line("our line")
    os.write(1, b"C-level chatter\\n")
    os.write(2, b"C-level warning\\n")
    print("a stray print")
    warnings.warn("a library warning")
    con.detail("a detail line")
    with con.stage("stage") as say:
        say.append("done")
    for _ in con.bar(range(3), desc="bar"):
        pass
print("after the console")
"""
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    lines = [line.strip("\r ") for line in proc.stdout.replace("\r", "\n").splitlines()]
    assert "our line" in lines and "after the console" in lines
    assert any(line.startswith("stage") and "done" in line and line.endswith(" s")
               for line in lines)
    assert "C-level" not in proc.stdout + proc.stderr and "stray" not in proc.stdout
    assert "warning" not in proc.stderr and "detail" not in proc.stdout
    log = (tmp_path / "run.log").read_text()
    for text in ("our line", "C-level chatter", "C-level warning", "a stray print",
                 "a library warning", "a detail line"):
        assert text in log, text


def test_verbose_console_redirects_nothing(tmp_path, capfd):
    from tacpromp_app.console import Console
    with Console(tmp_path / "run.log", verbose=True) as con:
        os.write(1, b"C-level chatter\n")
        con.detail("a detail line")
    out = capfd.readouterr().out
    assert "C-level chatter" in out and "a detail line" in out
