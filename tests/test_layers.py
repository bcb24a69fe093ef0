"""The scene's cores import no viser, asyncio server or simulator: they run anywhere (style guide: pure cores)."""

import subprocess
import sys

CORES = ["frames", "vessels", "mapping", "prediction", "flythrough", "handle", "manual_wiimote", "wire"]


def test_cores_do_not_import_viser_or_the_simulator():
    code = (
        "import sys\n"
        + "".join(f"import app.scene.{m}\n" for m in CORES)
        + "bad = [m for m in ('viser', 'app.sim', 'fastapi', 'uvicorn') if m in sys.modules]\n"
        + "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "", f"pure scene cores pulled in {out.stdout.strip()}"
