"""The calibration fit's rule (scripts/fit_bound_calibration.py): pooled per family, a bin's own factor only on
a clear difference, sized by independent elements rather than observations (issue 12)."""

import importlib.util
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def fit() -> ModuleType:
    spec = importlib.util.spec_from_file_location("fit_bound_calibration", REPO / "scripts" / "fit_bound_calibration.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _group(
    rng: np.random.Generator, family: str, b: int, scale: float, elements: int, per_element: int, first_id: int
) -> tuple[tuple[str, int], list[Any]]:
    """``elements`` elements, each seen ``per_element`` times with one shared error ratio (like a size ratio)."""
    out: list[Any] = []
    for e in range(elements):
        ratio = scale * abs(rng.normal())
        out += [(ratio, 1.0, 0.0, (0, first_id + e))] * per_element
    return (family, b), out


def _single(fit: ModuleType, groups: dict[tuple[str, int], list[Any]]) -> dict[str, dict[str, Any]]:
    now = {k: 1.0 for k in groups}
    out: dict[str, dict[str, Any]] = fit.fit_family(
        groups, now, fit._quantile_factor, lambda err, raw, floor, f: float(np.mean(err <= f * raw))
    )
    return out


def test_bins_alike_share_the_pooled_factor_and_a_clear_outlier_gets_its_own(fit: ModuleType) -> None:
    rng = np.random.default_rng(1)
    groups = dict(_group(rng, "mono", b, 1.0, 120, 3, 1000 * b) for b in range(3))
    groups.update([_group(rng, "mono", 3, 0.4, 120, 3, 3000)])  # errors 2.5x smaller beyond 60 m
    out = _single(fit, groups)
    rest = np.concatenate([[x[0] for x in groups[("mono", b)]] for b in range(3)])
    assert out["mono/pool"]["fitted"] == pytest.approx(np.quantile(rest, 0.9), abs=1e-3)  # refit without the outlier
    assert {out[f"mono/{b}"]["chosen"] for b in range(3)} == {out["mono/pool"]["fitted"]}
    assert out["mono/3"]["chosen"] == out["mono/3"]["fitted"] < 0.6 * out["mono/pool"]["fitted"]
    assert out["mono/3"]["elements"] == 120 and out["mono/3"]["n"] == 360
    assert 0.85 <= out["mono/3"]["coverage_chosen"] <= 0.95


def test_many_observations_of_few_elements_do_not_earn_a_factor(fit: ModuleType) -> None:
    rng = np.random.default_rng(2)
    groups = dict(_group(rng, "lidar", b, 1.0, 100, 2, 1000 * b) for b in range(3))
    groups.update([_group(rng, "lidar", 3, 0.3, 20, 50, 3000)])  # 1000 observations, 20 elements (< MIN_ELEMENTS)
    out = _single(fit, groups)
    assert out["lidar/3"]["n"] == 1000 and out["lidar/3"]["elements"] == 20 < fit.MIN_ELEMENTS
    assert out["lidar/3"]["fitted"] is None and out["lidar/3"]["chosen"] == out["lidar/all"]["fitted"]


def test_a_family_of_too_few_elements_keeps_one(fit: ModuleType) -> None:
    rng = np.random.default_rng(3)
    groups = dict([_group(rng, "triangulated", 3, 0.2, 10, 5, 0)])
    out = _single(fit, groups)
    assert out["triangulated/3"]["chosen"] == 1.0 and out["triangulated/all"]["fitted"] is None
