"""atomlib.instrument: the species facts the drivers use, the shared option checks, and the layering it makes
possible (drivers never import the simulator; the twins never import the driver adapters)."""

from __future__ import annotations

from dataclasses import fields

import pytest

from atomlib.instrument import SPECIES, Species, as_species, check_int, check_real
from atomlib.sim.presets import SPECIES_PRESETS, get_species


def test_every_preset_extends_the_instrument_facts_of_its_species():
    assert set(SPECIES) == set(SPECIES_PRESETS)
    for key, facts in SPECIES.items():
        preset = get_species(key)
        assert isinstance(preset, Species)
        assert {f.name: getattr(preset, f.name) for f in fields(Species)} == {
            f.name: getattr(facts, f.name) for f in fields(Species)
        }


def test_as_species_passes_facts_and_presets_through_and_names_the_allowed_keys():
    assert as_species("ag") is SPECIES["ag"]
    preset = get_species("co_highbias")
    assert as_species(preset) is preset
    allowed = r"\['ag', 'co_close', 'co_highbias'\]"
    with pytest.raises(ValueError, match=rf"unknown species 'cu'; allowed: {allowed}"):
        as_species("cu")


def test_species_action_ranges_must_lie_inside_their_limits():
    base = SPECIES["ag"]
    with pytest.raises(ValueError, match=r"Species\(x\)\.bias_mV=\(5\.0, 50\.0\) lies outside"):
        Species(key="x", label="x", a_nm=base.a_nm, bias_mV=(5.0, 50.0), conductance_uA_per_V=(3.0, 6.0),
                limits=base.limits)


def test_option_checks_name_the_value_and_what_is_allowed():
    check_int("n", 3, 1)
    check_real("t_s", 0.0, 0, strict=False, unit=" s")
    with pytest.raises(ValueError, match=r"ramp_steps_per_decade must be an integer >= 1, got 0"):
        check_int("ramp_steps_per_decade", 0, 1)
    with pytest.raises(ValueError, match=r"ramp_step_ms must be an integer >= 0 \(ms\), got 1\.5"):
        check_int("ramp_step_ms", 1.5, 0, unit=" (ms)")
    with pytest.raises(ValueError, match=r"poll_interval_s must be >= 0 s, got -1"):
        check_real("poll_interval_s", -1, 0, strict=False, unit=" s")
    with pytest.raises(ValueError, match=r"scan_timeout_s must be > 0, got nan"):
        check_real("scan_timeout_s", float("nan"), 0, strict=True)


def _imports(graph, importer: str, imported: str) -> bool:
    return bool(graph.find_shortest_chains(importer=importer, imported=imported))


def test_layers_drivers_never_import_the_simulator_and_twins_never_import_the_adapters():
    grimp = pytest.importorskip("grimp")
    g = grimp.build_graph("atomlib", cache_dir=None)
    assert g.find_modules_directly_imported_by("atomlib.instrument") <= {"atomlib.lattice"}
    assert not _imports(g, "atomlib.drivers", "atomlib.sim")
    for adapter in ("atomlib.drivers.createc", "atomlib.drivers.nanonis"):
        assert not _imports(g, "atomlib.sim", adapter)
    assert not _imports(g, "atomlib.sim", "atomlib.backends")
    assert not _imports(g, "atomlib.drivers", "atomlib.backends")
