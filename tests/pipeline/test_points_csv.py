"""The GCP / image-point CSV reader the calibration commands share: what it accepts and what it names."""

from __future__ import annotations

import numpy as np
import pytest

from server.commands.pipeline._calibration_io import read_points_csv
from shared.errors import SlopewatchError


def test_points_csv_reads_a_spreadsheet_export_with_a_bom(tmp_path):
    path = tmp_path / "gcps.csv"
    path.write_bytes("\ufefflabel, X ,Y,Z\nF2,49.6,192.1,71.7\n F11 ,60.1,211.6,71.8\n".encode())
    pts = read_points_csv(path, ("X", "Y", "Z"))
    assert sorted(pts) == ["F11", "F2"] and np.allclose(pts["F11"], [60.1, 211.6, 71.8])


@pytest.mark.parametrize(("text", "message"), [
    ("label,x,y\nA,1,2\nA,3,4\n", "line 3: label 'A' appears twice"),
    ("x,y,label\n1,2\n", "line 2: no label"),
    ("label,x,y\nA,1,two\n", "line 2: expected numbers"),
    ("label,x\nA,1\n", "missing column(s) ['y']"),
    ("label,x,y\n", "no points"),
])
def test_points_csv_names_the_bad_line(tmp_path, text, message):
    path = tmp_path / "pts.csv"
    path.write_text(text)
    with pytest.raises(SlopewatchError) as err:
        read_points_csv(path, ("x", "y"))
    assert message in str(err.value)
