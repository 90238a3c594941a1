// E-STOP presses for bench/console_estop.py: the page as an operator uses it, REPETITIONS times.
// Env: CONSOLE_URL, REPETITIONS (30), WHILE (autonomous | idle), SCREENSHOT (optional path).
// Says {"event": "press", rep, t_call_ms, t_event_ms, mode_before} per press (wall-clock ms), then
// {"event": "result", …} or {"event": "failed", error}.
import { runInBrowser, say, until, watchErrors } from "./lib.mjs";

const url = process.env.CONSOLE_URL;
const repetitions = Number(process.env.REPETITIONS || 30);
const mode = process.env.WHILE || "autonomous";
const modeIs = (...modes) => modes.map((m) => `"${m}"`).join(",");

await runInBrowser(async (browser) => {
  const page = await browser.newPage({ viewport: { width: 1400, height: 900 } });
  const errs = watchErrors(page);
  const pageMode = () => page.evaluate(() => window.__bilivla.status?.state?.mode ?? null);
  const waitMode = (modes, what, timeout = 10_000) =>
    until(page, new Function(`const s = window.__bilivla.status; return window.__bilivla.edgeOk() && !!s.state && [${modeIs(...modes)}].includes(s.state.mode);`), what, timeout);

  await page.goto(url);
  await waitMode(["idle"], "the edge idle and seen", 30_000);
  if (mode === "autonomous") {
    await page.click("#stage-entry");
    await until(page, () => window.__bilivla.status.state.stage === "entry", "stage entry");
  }
  for (let rep = 0; rep < repetitions; rep++) {
    if (mode === "autonomous" && (await pageMode()) === "idle") {
      await until(page, () => !document.getElementById("btn-enable").disabled, "Enable enabled");
      await page.click("#btn-enable");
      await waitMode(["autonomous", "fallback", "fault"], "autonomy");
      await page.waitForTimeout(100 + Math.random() * 300); // somewhere inside a step
    }
    const modeBefore = await pageMode();
    const before = await page.evaluate(() => window.__bilivla.estops.length);
    const tCall = performance.timeOrigin + performance.now();
    await page.click("#estop");
    await until(page, (n) => window.__bilivla.estops.length > n, "the press registered", 5000, before);
    const tEvent = await page.evaluate(() => window.__bilivla.estops.at(-1).t_ms);
    say("press", { rep, t_call_ms: tCall, t_event_ms: tEvent, mode_before: modeBefore });
    await waitMode(["estop"], "MODE ESTOP on the page", 5000);
    if (rep === repetitions - 1 && process.env.SCREENSHOT) await page.screenshot({ path: process.env.SCREENSHOT });
    await page.click("#btn-reset");
    await page.click("#confirm-yes");
    await waitMode(["idle"], "idle after reset", 5000);
  }
  say("result", { browser: browser.version(), errors: errs.errors });
  return errs.errors.length ? 1 : 0;
});
