"""The README's Python API example runs as written, and every public name resolves."""

from __future__ import annotations

import contextlib
import io
import math
import os
import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def readme_example() -> str:
    text = (REPO / 'README.md').read_text()
    m = re.search(r'<!-- api-example -->\n```python\n(.*?)```\n<!-- /api-example -->', text, re.S)
    assert m, 'the README has no api-example block'
    return m.group(1)


def test_every_public_name_resolves() -> None:
    import ude_piezo_control as upc

    for name in upc.__all__:
        assert getattr(upc, name) is not None, name
    assert set(upc.__all__) <= set(dir(upc))


def test_the_readme_example_runs_verbatim(tmp_path: Path, domain_id: int) -> None:
    from ude_piezo_control.analysis.runs import simulate_run
    from ude_piezo_control.config import build_config
    from ude_piezo_control.nodes.experiment import experiment_run

    code = readme_example()
    assert len([ln for ln in code.splitlines() if ln.strip()]) == 5
    old = Path.cwd()
    os.chdir(tmp_path)
    try:
        experiment_run(
            build_config(frequency_hz=1100.0), 0.05, bag_dir='runs/demo', domain_id=domain_id
        )
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            exec(compile(code, 'README.md', 'exec'), {})
        assert (tmp_path / 'fig6.png').stat().st_size > 10_000
    finally:
        os.chdir(old)
    first, second = out.getvalue().splitlines()[:2]
    want = simulate_run(build_config(frequency_hz=1100.0), 0.1)['rms_ref_error_m']
    assert math.isclose(float(first), want, rel_tol=1e-15)
    assert "'ude:paper'" in second and "'pid'" in second
