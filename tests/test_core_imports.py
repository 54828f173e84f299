"""The core (build, review, export, evaluate; also ingest and predict without a model) never imports torch."""

import subprocess
import sys


def test_core_modules_do_not_import_model_packages():
    code = (
        "import sys\n"
        "import v2c_data.cli, v2c_data.ssv2, v2c_data.review.app, v2c_data.export, v2c_data.evaluate\n"
        "import v2c_data.ingest, v2c_data.pipeline.predict\n"
        "print(sorted(m for m in ('torch', 'torchvision', 'transformers') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
