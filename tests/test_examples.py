"""The examples: contact sheet, estimation and grounding pictures."""
import defcorn_env  # noqa: F401
# open_clip before any GL context: its torch import chain loads triton, which crashes once EGL is current.
import defcorn_agent.grounding.clip  # noqa: F401,E402

import importlib.util
import json
from pathlib import Path

from PIL import Image

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "contact_sheet.py"


def test_contact_sheet_example_writes_picture_and_scene_specs(tmp_path):
    spec = importlib.util.spec_from_file_location("contact_sheet_example", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = module.main(["--scenes", "2", "--views", "2", "--size", "48", "64", "--out", str(tmp_path / "sheet.png")])
    with Image.open(out) as im:
        assert im.width > 300
    scenes = json.loads(out.with_suffix(".json").read_text())
    assert [s["kind"] for s in scenes] == ["table", "shelf"]


def test_estimate_scene_example_draws_every_sample(tmp_path):
    spec = importlib.util.spec_from_file_location("estimate_scene_example", EXAMPLE.with_name("estimate_scene.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = module.main(["--untrained", "--size", "16", "28", "--samples", "2", "--threshold", "0",
                       "--out", str(tmp_path / "estimate.png")])
    with Image.open(out) as im:
        assert im.width > 300 and im.height > 200


def test_ground_command_example_draws_the_score_maps(tmp_path):
    spec = importlib.util.spec_from_file_location("ground_command_example", EXAMPLE.with_name("ground_command.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = module.main(["--untrained", "--threshold", "0", "--size", "32", "56", "--out", str(tmp_path / "g.png")])
    with Image.open(out) as im:
        assert im.width > 300 and im.height > 200
