"""The README's Python snippets run as printed (a newcomer's first try)."""

import os
import pathlib
import re
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[3]
DATA = ROOT.parent / "shared" / "data"


def test_readme_python_snippets_run(tmp_path):
    pytest.importorskip("PIL")
    if not (DATA / "7scenes-redkitchen").is_dir():
        pytest.skip("skipping: ../shared/data missing")
    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S)
    assert len(blocks) >= 2, "the README shows Reconstruction and Engine snippets"
    script = tmp_path / "readme.py"
    script.write_text("\n".join(blocks))
    # Run from elsewhere than the repository root, with the data folder named by the
    # environment variable the README documents.
    env = dict(os.environ, OCCLUDE_DATA=str(DATA))
    out = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr
    assert re.search(r"^\d+ triangles$", out.stdout, re.M), out.stdout
    m = re.search(r"^(\d+) fused, (\d+) dropped, (\d+) sectors$", out.stdout, re.M)
    assert m, out.stdout
    fused, dropped, sectors = map(int, m.groups())
    assert fused + dropped == 50 and fused >= 1 and sectors >= 1, out.stdout
    assert (tmp_path / "kitchen.ply").stat().st_size > 0
