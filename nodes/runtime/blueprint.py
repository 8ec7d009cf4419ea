"""The one Rerun blueprint of a rig session: the 3D scene, the cameras' images, the video, sync."""

from __future__ import annotations


def rig_blueprint(cameras: list[str] | None = None, eye: tuple[list[float], list[float]] | None = None):
    """3D world (frustums with images, points, proxies, virtual path) beside the rendered frame,
    the real images in a grid, and the clock statistics over time.

    ``eye``: (position, look target) of the 3D view (``viz.rig_eye`` once a geometry is known);
    without it the viewer frames the whole scene."""
    import rerun.blueprint as rrb

    cams = cameras or []
    eye_kw = {} if eye is None else {"eye_controls": rrb.EyeControls3D(position=eye[0], look_target=eye[1],
                                                                       eye_up=[0.0, 0.0, 1.0])}
    # The photo with the subject mask over it (the inpainted background has its own entity).
    image_views = [rrb.Spatial2DView(origin=f"world/cams/{c}", contents=["$origin/image", "$origin/mask"], name=c)
                   for c in cams]
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(
                rrb.Spatial3DView(origin="/", contents="world/**", name="rig", **eye_kw),
                rrb.Spatial2DView(origin="render/frame", name="bullet time"),
                column_shares=[3, 2],
            ),
            rrb.Horizontal(
                rrb.Grid(*image_views, name="cameras") if image_views
                else rrb.Spatial2DView(origin="capture", name="captures"),
                rrb.Tabs(rrb.TimeSeriesView(origin="sync", name="clock sync"),
                         rrb.Spatial2DView(origin="preview", name="aiming preview")),
                column_shares=[3, 2],
            ),
            row_shares=[3, 2],
        ),
        collapse_panels=True,
    )
