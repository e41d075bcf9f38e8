"""Saving figures (atomlib.figures.style)."""


from atomlib.figures import sites, style


def test_save_figure_writes_png_and_pdf(tmp_path):
    paths = style.save_figure(sites.fig1b_adsorption_sites(), str(tmp_path / "f"))
    assert [p.endswith(ext) for p, ext in zip(paths, ("png", "pdf"))] == [True, True]
    assert not list(tmp_path.glob(".*tmp"))
