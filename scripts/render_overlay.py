#!/usr/bin/env python
"""Render a still of what the rerun viewer shows, as a PNG (for docs/viewer.md).

Left: the 3D view -- the body's 11 truncated cones (the same triangle mesh :func:`trackerd.outputs.viewer.cone_mesh`
logs), the skeleton and the camera frusta. Right: one camera view -- a synthetic image with the model's
silhouette tinted (each cone's image is the convex hull of its two projected end circles, which is
exact for a truncated cone in front of the camera), the projected cone outlines
(:func:`trackerd.outputs.viewer.cone_outlines`) and the projected skeleton, coloured by fitness as the viewer
does. Everything goes through :meth:`trackerd.model.camera.Camera.project`.

    python scripts/render_overlay.py --out docs/img/viewer_overlay.jpg
"""
from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection  # noqa: E402

from trackerd.model.body import BONES, DOF_INDEX, forward_kinematics, get_body, neutral_pose  # noqa: E402
from trackerd.model.camera import Camera  # noqa: E402
from trackerd.outputs.viewer import ESTIMATE_BONE_COLOR, SILHOUETTE_COLOR, cone_mesh, cone_outlines, fitness_color  # noqa: E402


def sample_pose(body):
    """A mid-stride pose: one thigh forward, the other knee bent, arms swinging, slight twist."""
    s = neutral_pose(body, x=0.2, y=-0.1, yaw=0.5)
    for name, v in {"l_hip_flex": 0.45, "r_hip_flex": -0.25, "r_knee_flex": 0.6, "l_knee_flex": 0.1,
                    "l_shoulder_flex": -0.4, "r_shoulder_flex": 0.5, "r_elbow_flex": 0.8, "l_elbow_flex": 0.3,
                    "torso_twist": 0.15, "torso_flex": 0.08, "head_flex": 0.1}.items():
        s[DOF_INDEX[name]] = v
    return s


def rig(width=960, height=540):
    cams = []
    for i, a in enumerate(np.radians([20, 110, 200, 290])):
        cams.append(Camera.looking_at(f"cam{i}", [4.2 * np.cos(a), 4.2 * np.sin(a), 2.2], [0.2, -0.1, 0.9],
                                      width, height, fov_x_deg=60))
    return cams


def frustum_lines(cam: Camera, depth=0.5):
    """World-space segments of a camera's viewing pyramid (centre to the image corners at ``depth``)."""
    corners = np.array([[0, 0], [cam.width - 1, 0], [cam.width - 1, cam.height - 1], [0, cam.height - 1]], float)
    rays = cam.pixel_rays(corners)
    C = cam.center
    pts = C + rays * depth / (rays @ cam.R[2])[:, None]
    segs = [[C, p] for p in pts] + [[pts[i], pts[(i + 1) % 4]] for i in range(4)]
    return segs


def camera_overlay(cam: Camera, fk, joints, fitness):
    """The camera view the viewer logs: image, tinted silhouette, projected outlines and skeleton (RGB)."""
    h, w = cam.height, cam.width
    yy = np.linspace(0, 1, h)[:, None, None]
    img = (np.array([70, 80, 95]) + yy * np.array([60, 55, 40])).astype(np.uint8) * np.ones((1, w, 1), np.uint8)
    sil = np.zeros((h, w), np.uint8)
    rings, gens = cone_outlines(fk.A, fk.B, fk.radii, cam.center, n=32)
    for k in range(rings.shape[0]):
        uv = cam.project(rings[k].reshape(-1, 3))
        hull = cv2.convexHull(np.round(uv).astype(np.int32))
        cv2.fillConvexPoly(sil, hull, 1)
    tint = np.array(SILHOUETTE_COLOR[:3])
    out = img.copy()
    out[sil > 0] = (0.55 * img[sil > 0] + 0.45 * tint).astype(np.uint8)
    col = tuple(int(c) for c in fitness_color(fitness)[:3])
    for poly in list(rings.reshape(-1, rings.shape[2], 3)) + list(gens.reshape(-1, 2, 3)):
        uv = cam.project(poly)
        cv2.polylines(out, [np.round(uv * 4).astype(np.int32)], False, col, 2, cv2.LINE_AA, shift=2)
    juv = cam.project(joints)
    for a, b in BONES:
        cv2.line(out, tuple(np.round(juv[a] * 4).astype(int)), tuple(np.round(juv[b] * 4).astype(int)),
                 ESTIMATE_BONE_COLOR, 2, cv2.LINE_AA, shift=2)
    for p in juv:
        cv2.circle(out, tuple(np.round(p * 4).astype(int)), 4 * 4, col, -1, cv2.LINE_AA, shift=2)
    ys, xs = np.nonzero(sil)
    return out, (xs.min(), xs.max(), ys.min(), ys.max())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs/img/viewer_overlay.jpg")
    ap.add_argument("--camera", type=int, default=0, help="which of the 4 cameras to overlay")
    ap.add_argument("--fitness", type=float, default=0.18, help="fitness for the colouring (0 best)")
    ap.add_argument("--body", default="medium")
    ap.add_argument("--headless", action="store_true", help="accepted for script smoke tests (always headless)")
    args = ap.parse_args(argv)

    body = get_body(args.body)
    state = sample_pose(body)
    fk = forward_kinematics(state, body)
    cams = rig()
    cam = cams[args.camera]

    J = fk.joints
    v, _, tri = cone_mesh(fk.A, fk.B, fk.radii, n=20)
    face_rgba = fitness_color(args.fitness, alpha=150) / 255.0
    bone_rgb = np.array(ESTIMATE_BONE_COLOR) / 255.0 * 0.35     # darker on the white page
    joint_rgb = fitness_color(args.fitness)[:3] / 255.0 * 0.6

    fig = plt.figure(figsize=(15, 5.4), dpi=110)

    def body_3d(ax, lw):
        ax.add_collection3d(Poly3DCollection(v[tri], facecolors=face_rgba, edgecolors=(0, 0, 0, 0.06),
                                             linewidths=0.2))
        ax.add_collection3d(Line3DCollection([[J[a], J[b]] for a, b in BONES], colors=[bone_rgb], linewidths=lw))
        ax.scatter(*J.T, color=joint_rgb, s=4 * lw, depthshade=False)

    def floor(ax, half, step):
        for x in np.arange(-half, half + 1e-9, step):
            ax.plot([x, x], [-half, half], [0, 0], color="0.85", lw=0.6)
            ax.plot([-half, half], [x, x], [0, 0], color="0.85", lw=0.6)

    ax = fig.add_subplot(1, 3, 1, projection="3d")
    body_3d(ax, 1.2)
    for c in cams:
        sel = c is cam
        ax.add_collection3d(Line3DCollection(frustum_lines(c, 0.6), colors="tab:blue" if sel else "0.45",
                                             linewidths=1.4 if sel else 1.0))
        ax.text(*(c.center + [0, 0, 0.25]), c.name, fontsize=8, color="tab:blue" if sel else "0.3")
    floor(ax, 4.0, 1.0)
    ax.set_xlim(-4.2, 4.2)
    ax.set_ylim(-4.2, 4.2)
    ax.set_zlim(0, 2.8)
    ax.set_box_aspect((8.4, 8.4, 2.8), zoom=1.25)
    ax.view_init(elev=24, azim=-60)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title("3D view: rig (camera frusta) and subject", fontsize=10)

    ax = fig.add_subplot(1, 3, 2, projection="3d")
    body_3d(ax, 2.0)
    floor(ax, 1.0, 0.25)
    c0 = np.array([J[0, 0], J[0, 1]])
    ax.set_xlim(c0[0] - 0.9, c0[0] + 0.9)
    ax.set_ylim(c0[1] - 0.9, c0[1] + 0.9)
    ax.set_zlim(0, 1.9)
    ax.set_xticks(np.round(np.arange(c0[0] - 0.5, c0[0] + 0.9, 0.5), 1))
    ax.set_yticks(np.round(np.arange(c0[1] - 0.5, c0[1] + 0.9, 0.5), 1))
    ax.tick_params(labelsize=7)
    ax.set_box_aspect((1.8, 1.8, 1.9), zoom=1.1)
    ax.view_init(elev=12, azim=-35)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m, up)")
    ax.set_title(f"11 truncated cones + skeleton (fitness {args.fitness:.2f})", fontsize=10)

    ax2 = fig.add_subplot(1, 3, 3)
    img, (x0, x1, y0, y1) = camera_overlay(cam, fk, J, args.fitness)
    m = int(0.25 * (y1 - y0))
    ys, xs = slice(max(0, y0 - m), min(cam.height, y1 + m)), slice(max(0, x0 - 2 * m), min(cam.width, x1 + 2 * m))
    ax2.imshow(img[ys, xs], extent=(xs.start - 0.5, xs.stop - 0.5, ys.stop - 0.5, ys.start - 0.5))
    ax2.set_title(f"camera view {cam.name} (cropped, pixels): silhouette tinted,\nprojected cone outlines and skeleton",
                  fontsize=10)
    ax2.tick_params(labelsize=7)
    fig.tight_layout()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
