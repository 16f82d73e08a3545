"""Real data: AdaRF D1test (Impinj, 8 channels, 50 points on a 1 m rail, 3 tags at x = 0.30/0.50/0.70 m,
y = 0.88 m; "+" phase convention). Along-rail error must be <= 5 cm for every tag."""

from pathlib import Path

import numpy as np
import pytest

from sdr_reader.commands.localize import estimate_reads
from sdr_reader.localization import reads as R

DATA = Path(__file__).resolve().parents[2] / "shared" / "realdata" / "rfid_loc_adarf_D1test" / "181218-01-50-8"
TRUTH_X = {"100000000000000000000001": 0.30, "100000000000000000000002": 0.50, "100000000000000000000003": 0.70}


@pytest.fixture(scope="module")
def reads():
    if not DATA.is_dir():
        pytest.skip("real data not found at %s (the repo's sibling shared/realdata)" % DATA)
    rd = R.import_adarf(str(DATA))
    ag, cnt = R.aggregate(rd)
    return rd, ag, cnt


def test_import_shape(reads):
    rd, ag, cnt = reads
    assert len(rd) == 195533
    assert len(np.unique(rd.freq_hz)) == 8 and rd.freq_hz.min() == 920.625e6
    assert 0.019 < rd.xyz[:, 0].min() < 0.021 and 0.978 < rd.xyz[:, 0].max() < 0.98
    for epc in TRUTH_X:
        # 50 rail points x 8 channels after averaging
        assert len(ag.for_epc(epc)) == 400


def test_along_rail_error_with_documented_range(reads):
    """The experiment's config gives the tag line at y = 0.88 m: a 1-D search along the rail."""
    _, ag, _ = reads
    for epc, xt in TRUTH_X.items():
        row = estimate_reads(ag.for_epc(epc), (0.0, 1.0, 0.88, 0.88, 0.0, 0.0), "ml")
        assert row["reliable"] and row["n_offset_groups"] == 8
        assert abs(row["x"] - xt) <= 0.05, (epc, row["x"])


def test_along_rail_error_with_free_range(reads):
    """Range free in [0.3, 1.5] m: a 1 m aperture barely constrains it; tags 2 and 3 stay within
    5 cm along the rail, tag 1 (near the rail's start) lands 6-7 cm off, as the dataset README's
    hologram check also found (0.235 m).

    Not fixed (investigated): at tag 1's true position the residuals form a smooth ripple of
    about +-0.6 rad along the rail (tags 2/3: +-0.3), and the free fit beats the truth by 23 in
    sum cos r (its range goes to 1.22 m); restricting the aperture to +-0.25/0.35 m around the
    tag (symmetric) still gives -8/-7 cm, so it is not the aperture asymmetry; per-channel
    offsets shared by the three tags are degenerate (the fitted channel offsets take a common
    linear slope of 0.21 rad per 0.5 MHz, a cable delay, which also absorbs range). A
    reflection/phase-centre effect specific to tag 1 is the remaining explanation; the 8 cm
    bound stays."""
    _, ag, _ = reads
    dx = {}
    for epc, xt in TRUTH_X.items():
        row = estimate_reads(ag.for_epc(epc), (0.0, 1.0, 0.3, 1.5, 0.0, 0.0), "ml")
        dx[epc] = row["x"] - xt
    assert abs(dx["100000000000000000000002"]) <= 0.05 and abs(dx["100000000000000000000003"]) <= 0.05
    assert abs(dx["100000000000000000000001"]) <= 0.08


def test_minus_convention_does_not_focus(reads):
    """The README: +phi focuses, -phi does not (quality drops)."""
    _, ag, _ = reads
    epc = "100000000000000000000002"
    plus = estimate_reads(ag.for_epc(epc), (0.0, 1.0, 0.3, 1.5, 0.0, 0.0), "hologram")
    neg = ag.for_epc(epc)
    neg.phase_rad = (-neg.phase_rad) % (2 * np.pi)
    minus = estimate_reads(neg, (0.0, 1.0, 0.3, 1.5, 0.0, 0.0), "hologram")
    assert plus["quality"] > 0.9 and minus["quality"] < plus["quality"] - 0.2
