"""Open a topopt-gran time series in ParaView and save a screenshot of one step: beads as spheres of
their radius, coloured by their total energy, seen from the top.

    topopt-gran simulate single_intruder --vtk out/vtk --vtk-every 20
    pvpython examples/paraview_screenshot.py out/vtk/series.pvd out/frame.png [--time 4e-4]

Run with ParaView's ``pvpython`` (``paraview.simple``, the steps of docs/paraview.md; a ParaView
built for X without a display: ``xvfb-run -a pvpython ...``); with plain ``python`` where ParaView
is not installed it draws the same picture with pyvista. Prints what it drew as JSON (the time
shown, the particles, the largest energy, the engine).
"""
import argparse
import json


def paraview_screenshot(pvd, png, time, size):
    from paraview import simple as pv

    reader = pv.PVDReader(FileName=pvd)
    times = list(reader.TimestepValues)
    t = min(times, key=lambda s: abs(s - time)) if time is not None else times[len(times) // 2]
    view = pv.GetActiveViewOrCreate("RenderView")
    view.ViewSize = list(size)
    view.ViewTime = t
    glyph = pv.Glyph(Input=reader, GlyphType="Sphere")
    glyph.GlyphType.ThetaResolution = glyph.GlyphType.PhiResolution = 32
    glyph.OrientationArray = ["POINTS", "No orientation array"]
    glyph.ScaleArray = ["POINTS", "radius"]
    glyph.ScaleFactor = 2.0  # the sphere source has radius 0.5: diameter 2 R
    glyph.GlyphMode = "All Points"
    shown = pv.Show(glyph, view)
    pv.ColorBy(shown, ("POINTS", "energy"))
    shown.RescaleTransferFunctionToDataRange(True, False)
    shown.SetScalarBarVisibility(view, True)
    view.CameraPosition, view.CameraFocalPoint, view.CameraViewUp = [0, 0, 1], [0, 0, 0], [0, 1, 0]
    view.CameraParallelProjection = 1
    view.ResetCamera()
    pv.SaveScreenshot(png, view, ImageResolution=list(size))
    data = pv.servermanager.Fetch(reader)
    energy = data.GetPointData().GetArray("energy").GetRange()
    return {"engine": "paraview", "time": t, "particles": data.GetNumberOfPoints(), "energy_max_J": energy[1]}


def pyvista_screenshot(pvd, png, time, size):
    import pyvista

    reader = pyvista.PVDReader(pvd)
    times = list(reader.time_values)
    t = min(times, key=lambda s: abs(s - time)) if time is not None else times[len(times) // 2]
    reader.set_active_time_value(t)
    grid = reader.read()[0]
    spheres = grid.glyph(geom=pyvista.Sphere(radius=0.5), scale="radius", factor=2.0, orient=False)
    plotter = pyvista.Plotter(off_screen=True, window_size=list(size))
    plotter.add_mesh(spheres, scalars="energy", cmap="viridis", scalar_bar_args={"title": "energy (J)"})
    plotter.view_xy()
    plotter.enable_parallel_projection()
    plotter.screenshot(png)
    plotter.close()
    return {"engine": "pyvista", "time": t, "particles": grid.n_points,
            "energy_max_J": float(grid.point_data["energy"].max())}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("pvd", help="the series index written by --vtk (series.pvd)")
    ap.add_argument("png", help="the screenshot to write")
    ap.add_argument("--time", type=float, default=None, help="time in s of the step shown (default: the middle one)")
    ap.add_argument("--size", type=int, nargs=2, default=(800, 600), help="image size in pixels (default 800 600)")
    args = ap.parse_args(argv)
    try:
        import paraview.simple  # noqa: F401
        draw = paraview_screenshot
    except ImportError:
        draw = pyvista_screenshot
    info = draw(args.pvd, args.png, args.time, args.size)
    print(json.dumps({**info, "png": args.png}))
    return info


if __name__ == "__main__":
    main()
