"""Published calibrations of real lenses and their scaling to another image size."""

from __future__ import annotations


def _scaled_intrinsics(calibration: dict, width: int, height: int):
    """fx, fy, cx, cy of a calibration at ``calibration["size"]``, for width x height: the
    image is scaled by the factor that fits its shorter side and cropped to the centre
    (pixel-centre convention: p -> (p + 0.5) s - 0.5)."""
    w0, h0 = calibration["size"]
    s = max(width / w0, height / h0)
    cx = (calibration["cx"] + 0.5) * s - 0.5 - (w0 * s - width) / 2
    cy = (calibration["cy"] + 0.5) * s - 0.5 - (h0 * s - height) / 2
    return {"fx": calibration["fx"] * s, "fy": calibration["fy"] * s, "cx": cx, "cy": cy}


#: Published calibrations of real lenses (docs/lenses.md), at their own image size: OpenCV
#: radial-tangential for the pinhole, OpenCV fisheye (equidistant Kannala-Brandt) for the rest.
CALIBRATIONS = {
    "euroc_cam0": dict(
        size=(752, 480), fx=458.654, fy=457.296, cx=367.715, cy=248.875,
        k1=-0.28340811, k2=0.07395907, p1=0.00019359, p2=1.76187114e-05,
    ),
    "tum_vi_cam0": dict(
        size=(512, 512), fx=190.978477, fy=190.973307, cx=254.931706, cy=256.897442,
        k1=0.0034823894, k2=0.0007150348, k3=-0.0020532361, k4=0.0002029367,
    ),
    "t265_fisheye1": dict(
        size=(848, 800), fx=285.0013, fy=285.1625, cx=424.4086, cy=404.7960,
        k1=-0.0063919, k2=0.0414807, k3=-0.0392293, k4=0.0069814,
    ),
    "flir_fisheye": dict(
        size=(2048, 1536), fx=1404.71094, fy=1404.82102, cx=1036.28659, cy=803.96812,
        k1=-0.06272791, k2=-0.06277119, k3=0.18076757, k4=-0.15256015,
    ),
}  # fmt: skip
