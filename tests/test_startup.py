"""``twmr --help`` stays light: it does not import matplotlib (python-control pulls it in at import)."""

from __future__ import annotations

import subprocess
import sys


def test_twmr_help_does_not_import_matplotlib() -> None:
    code = (
        "import sys\nfrom twmr.cli import main\n"
        "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('matplotlib', 'control')), file=sys.stderr)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert r.stderr.strip().splitlines()[-1] == "[]"
