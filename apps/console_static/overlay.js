// The paper's Fig. 5 overlays on a canvas: the twin of services/overlay.py (same geometry and colours,
// OpenCV's BGR written here as RGB). Drawn over the untouched JPEG the edge sent to the model.
//   box + category (green), bending arrow from the centre (yellow), axial circle top-right:
//   green forward, yellow stop, red backward.
// The supervisor's override is not drawn here: the page shows it as a DOM banner (see console.js).

export const GREEN = "rgb(60,200,60)";
export const YELLOW = "rgb(255,215,0)";
export const RED = "rgb(230,40,40)";
export const ARROW = "rgb(255,230,0)";

const AXIAL = { forward: GREEN, stop: YELLOW, backward: RED };

// services/domain.py _BEND_DIRECTIONS (x right, y down).
const BEND = {
  "left-up": [-1, -1], "left-down": [-1, 1], "right-up": [1, -1], "right-down": [1, 1],
  left: [-1, 0], right: [1, 0], up: [0, -1], down: [0, 1],
};

/**
 * Draw a frame and, when given, the overlays of the step that was decided on it.
 * @param {CanvasRenderingContext2D} ctx
 * @param {ImageBitmap|null} image
 * @param {{bbox: number[]|null, category: string, action: string|null}|null} overlay
 */
export function drawFrame(ctx, image, overlay) {
  const { width: w, height: h } = ctx.canvas;
  ctx.clearRect(0, 0, w, h);
  if (image) ctx.drawImage(image, 0, 0, w, h);
  if (!overlay) return;
  const scale = w / 640;
  const thick = Math.max(1, Math.round(2 * scale));
  const { bbox, category, action } = overlay;
  if (bbox) {
    const [x, y, bw, bh] = bbox;
    const x0 = x * w, y0 = y * h;
    ctx.strokeStyle = GREEN;
    ctx.lineWidth = thick;
    ctx.strokeRect(x0, y0, bw * w - 1, bh * h - 1);
    ctx.fillStyle = GREEN;
    ctx.font = `${Math.round(18 * scale)}px "DejaVu Sans", sans-serif`;
    const ty = y0 > 16 ? Math.max(14, y0 - 6) : y0 + 18 * scale;
    ctx.fillText(category || "", x0 + 4, ty);
  }
  if (!action) return;
  const cx = w / 2, cy = h / 2;
  const dir = BEND[action];
  if (dir) {
    const len = 70 * scale;
    const norm = Math.hypot(dir[0], dir[1]);
    const tx = cx + (dir[0] / norm) * len, ty = cy + (dir[1] / norm) * len;
    arrow(ctx, cx, cy, tx, ty, thick + 1, ARROW);
  }
  const colour = AXIAL[action];
  if (colour) {
    const r = 18 * scale, px = w - 34 * scale, py = 34 * scale;
    ctx.beginPath();
    ctx.arc(px, py, r, 0, 2 * Math.PI);
    ctx.fillStyle = colour;
    ctx.fill();
    ctx.lineWidth = 1;
    ctx.strokeStyle = "#fff";
    ctx.stroke();
  }
}

function arrow(ctx, x0, y0, x1, y1, width, colour) {
  // cv2.arrowedLine with tipLength 0.3: two barbs of 0.3 × the length at ±45°.
  const len = Math.hypot(x1 - x0, y1 - y0);
  const tip = 0.3 * len;
  const angle = Math.atan2(y1 - y0, x1 - x0);
  ctx.strokeStyle = colour;
  ctx.lineWidth = width;
  ctx.lineCap = "round";
  ctx.beginPath();
  ctx.moveTo(x0, y0);
  ctx.lineTo(x1, y1);
  for (const side of [-1, 1]) {
    ctx.moveTo(x1, y1);
    ctx.lineTo(x1 - tip * Math.cos(angle + side * Math.PI / 4), y1 - tip * Math.sin(angle + side * Math.PI / 4));
  }
  ctx.stroke();
}

/**
 * The paper's focus region (Sec. III-B: a target centre within τ = 44 px of the image centre is
 * "centred"), a dashed circle over the live view. `radiusPx` is at the frame's resolution.
 */
export function drawFocus(ctx, radiusPx, frameWidth) {
  const { width: w, height: h } = ctx.canvas;
  const r = radiusPx * (w / (frameWidth || 640));
  ctx.save();
  ctx.strokeStyle = "rgba(255,255,255,0.8)";
  ctx.lineWidth = 1.5;
  ctx.setLineDash([5, 4]);
  ctx.beginPath();
  ctx.arc(w / 2, h / 2, r, 0, 2 * Math.PI);
  ctx.stroke();
  ctx.restore();
}

/** Overlay of a step (ExecutedDecision JSON) as drawFrame wants it: what the edge executed. */
export function stepOverlay(step) {
  const d = step.decision;
  return {
    bbox: d && d.bbox ? d.bbox : null,
    category: d && d.target ? d.target : "",
    action: step.executed_action,
  };
}
