"""results/report.html is one self-contained page: tables rendered, every image embedded."""

from __future__ import annotations

import base64
import re

from PIL import Image

from benchmarks.report import to_html


def test_the_page_embeds_every_image_and_renders_tables(tmp_path):
    figs = tmp_path / "runs" / "t" / "figures"
    figs.mkdir(parents=True)
    Image.new("RGB", (4, 3), "red").save(figs / "arm.png")
    frames = [Image.new("RGB", (4, 3), c) for c in ("red", "blue")]
    frames[0].save(figs / "animation.gif", save_all=True, append_images=frames[1:])
    md = ("# report\n\n| task | cost |\n|---|---|\n| t | 0.5 |\n\n"
          "![arm](../runs/t/figures/arm.png)\n\n![anim](../runs/t/figures/animation.gif)\n")
    out = tmp_path / "results"
    out.mkdir()
    page = to_html(md, out)
    assert "<table>" in page and "<td>0.5</td>" in page
    sources = re.findall(r'src="([^"]+)"', page)
    assert len(sources) == 2 and all(s.startswith("data:image/") for s in sources)
    gif = sources[1].split("base64,")[1]
    assert base64.b64decode(gif) == (figs / "animation.gif").read_bytes()


def test_make_reproduce_redraws_every_figure_with_the_1000_start_multistart():
    """After `bb multistart runs/general --starts 1000`, the report's figures of the general
    task that draw the multi-start's best are drawn again, so they all show the same one."""
    import inspect
    from pathlib import Path

    from bbcli import plots

    make = (Path(__file__).resolve().parents[1] / "Makefile").read_text()
    after = make.replace("\\\n", " ").split("bb multistart runs/general --starts 1000")[1]
    redraw = next(ln for ln in after.splitlines() if "bb plot runs/general" in ln)
    shown = set(re.findall(r"--figure ([\w-]+)", redraw))
    draws_multistart = {name for name in plots.FIGURES
                        if "_multistart_best(" in inspect.getsource(
                            getattr(plots, name.replace("-", "_")))}
    assert draws_multistart and draws_multistart <= shown, draws_multistart - shown
