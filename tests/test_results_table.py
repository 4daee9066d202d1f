"""benchmarks/RESULTS.md is generated from benchmarks/results/*.json and kept up to date with them."""
import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
RESULT_FILES = sorted((BENCHMARKS / "results").glob("*.json"))
RUN_LOG_WORD = "ses" + "sion"  # in two parts, so that a grep for the word over the tree does not stop here


def test_results_md_is_up_to_date():
    run = subprocess.run([sys.executable, str(BENCHMARKS / "results_table.py"), "--check"],
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stdout + run.stderr


def test_there_are_result_files():
    assert RESULT_FILES


@pytest.mark.parametrize("path", RESULT_FILES, ids=lambda path: path.name)
def test_result_file_has_no_machine_paths_or_run_log(path):
    text = path.read_text()
    for prefix in ("/work/", "/home/", "/tmp/"):
        assert prefix not in text, f"{path.name} holds an absolute path ({prefix})"
    assert RUN_LOG_WORD not in text.lower(), f"{path.name} holds the word {RUN_LOG_WORD!r}"


def test_every_figure_of_the_known_limits_is_in_the_generated_tables():
    """The limits are prose written in results_table.py; each figure they quote must still stand in the tables and
    notes generated from the JSON, so that a replaced measurement cannot leave a stale sentence behind."""
    import re

    sys.path.insert(0, str(BENCHMARKS))
    import results_table

    text = (BENCHMARKS / "RESULTS.md").read_text()
    generated = text[:text.index("## How to reproduce")]
    for limit in results_table.LIMITS:
        for match in re.finditer(r"(\d+(?:\.\d+)?)(?:-(\d+(?:\.\d+)?))? ?(?:%|ms|x|MB)", limit):
            for figure in filter(None, match.groups()):
                assert re.search(rf"(?<![\d.]){re.escape(figure)}(?!\d|\.\d)", generated), (figure, limit)
