"""Pictures and plots: predictions and ground truth drawn as PNGs, training and benchmark curves.

    paint.py         numpy painters: bird's-eye views of grids, palettes, scale bar, legend
    paint3d.py       occupied voxels drawn in perspective (numpy)
    paint_points.py  labelled points from above and as a range image (numpy)
    render.py        panels composed into one PNG (matplotlib for the text and the file)
    plot.py          training runs' and `bench`'s curves (matplotlib)
    command.py       the `pointocc render` command's glue: labels files, sources, models

The painters need numpy only; matplotlib (the `plot` extra) is imported where a picture is
written, so the commands that draw nothing never import it.
"""
