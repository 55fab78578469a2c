// Where the FDF video is drawn inside its <video> element (object-fit: contain, centred), and
// the mapping between page (client) coordinates and the video's intrinsic pixels.

/**
 * The displayed picture's rectangle in client coordinates, and the scale from intrinsic video
 * pixels to CSS pixels; null while the video has no size yet.
 * @param {HTMLVideoElement} video
 */
export function contentRect(video) {
  const vw = video.videoWidth;
  const vh = video.videoHeight;
  if (!vw || !vh) return null;
  const r = video.getBoundingClientRect();
  if (!r.width || !r.height) return null;
  const scale = Math.min(r.width / vw, r.height / vh);
  const width = vw * scale;
  const height = vh * scale;
  return {
    left: r.left + (r.width - width) / 2,
    top: r.top + (r.height - height) / 2,
    width,
    height,
    scale,
    videoWidth: vw,
    videoHeight: vh,
  };
}

/**
 * Client coordinates -> intrinsic video pixels {u, v, inside}; ``inside`` is false on the
 * letterbox bars. ``size`` (the server's idea of the video size, {width, height}) rescales the
 * result when the decoded size differs from it. Null while the video has no size.
 */
export function clientToVideo(video, x, y, size = null) {
  const c = contentRect(video);
  if (!c) return null;
  let u = (x - c.left) / c.scale;
  let v = (y - c.top) / c.scale;
  const inside = u >= 0 && v >= 0 && u < c.videoWidth && v < c.videoHeight;
  if (size && size.width && size.height) {
    u *= size.width / c.videoWidth;
    v *= size.height / c.videoHeight;
  }
  return { u, v, inside };
}

/** Intrinsic video pixels (in ``size`` units when given) -> client coordinates {x, y}. */
export function videoToClient(video, u, v, size = null) {
  const c = contentRect(video);
  if (!c) return null;
  if (size && size.width && size.height) {
    u *= c.videoWidth / size.width;
    v *= c.videoHeight / size.height;
  }
  return { x: c.left + u * c.scale, y: c.top + v * c.scale };
}
