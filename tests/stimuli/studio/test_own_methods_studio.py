"""The studio lists and runs installed methods (entry points, group caristudy.methods)."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

import generators
from caristudy_common.contract import METHOD_ENTRY_POINT_GROUP
from stimuli.studio import decode

PLUGIN_ROOT = Path(__file__).resolve().parents[3] / "examples" / "plugin_method"


def test_an_installed_method_is_in_the_studio(live, tmp_path, monkeypatch, study_faces):
    info = tmp_path / "caristudy_scale2-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: caristudy_scale2\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[{METHOD_ENTRY_POINT_GROUP}]\n"
                                           "scale2 = caristudy_scale2.method:caricaturize\n")
    monkeypatch.syspath_prepend(str(PLUGIN_ROOT))
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        client = live.app.test_client()
        listed = {m["id"]: m for m in client.get("/api/methods").get_json()}
        assert set(generators.METHODS) <= set(listed)
        entry = listed["scale2"]
        assert (entry["source"], entry["label"], entry["study"], entry["error"]) == ("entry_point", "scale2",
                                                                                    False, None)
        assert [p["name"] for p in entry["params"]] == ["factor"] and "mean face" in entry["summary"]
        assert listed["edfm"]["source"] == "builtin" and listed["edfm"]["label"] == "EDFM"
        r = client.post("/api/mesh", json={"identity": {"index": 1}, "method": "scale2",
                                           "params": {"factor": 1.5}})
        assert r.status_code == 200, r.data[:200]
        header, arrays = decode(r.data)
        expected = generators.caricaturize("scale2", study_faces[1][1], factor=1.5)
        np.testing.assert_array_equal(arrays["positions"], expected.astype(np.float32).ravel())
    finally:
        for mod in ("caristudy_scale2.method", "caristudy_scale2"):
            sys.modules.pop(mod, None)
