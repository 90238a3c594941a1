// The console in headless Chromium against a live stack (tests/test_console.py drives it).
// Env: CONSOLE_URL, SCREENSHOT_DIR. Speaks lib.mjs's protocol: "wait" events at the points where
// Python acts (kills the console service, restarts it, kills the edge) and checks the edge over Zenoh.
import path from "node:path";
import { ask, runInBrowser, say, until, watchErrors } from "./lib.mjs";

const url = process.env.CONSOLE_URL;
const shots = process.env.SCREENSHOT_DIR;
const MOTION = ["#stage-entry", "#stage-lumen", "#stage-calculus", "#btn-enable", "#btn-resume", "#btn-reset"];

await runInBrowser(async (browser) => {
  const page = await browser.newPage({ viewport: { width: 1400, height: 980 } });
  const errs = watchErrors(page);
  const status = () => page.evaluate(() => window.__bilivla.status);
  const edgeIs = (mode, what, timeout = 10_000) =>
    until(page, (m) => window.__bilivla.edgeOk() && window.__bilivla.status.state?.mode === m, what, timeout, mode);
  const disabled = (sel) => page.$eval(sel, (el) => el.disabled);
  const canvasHash = () => page.evaluate(() => {
    const data = document.getElementById("video").getContext("2d").getImageData(0, 0, 640, 480).data;
    let h = 2166136261;
    for (let i = 0; i < data.length; i += 7) h = Math.imul(h ^ data[i], 16777619) >>> 0;
    return h;
  });
  const check = (ok, what) => { if (!ok) throw new Error(`check failed: ${what}`); };

  // 1. The page loads, sees the edge idle, and shows no error.
  await page.goto(url);
  await edgeIs("idle", "the edge idle on the page", 30_000);
  check(!(await page.isVisible("#lost")), "no EDGE LOST banner while the edge is up");
  check(!(await disabled("#estop")), "E-STOP enabled");
  check(await disabled("#btn-enable"), "Enable disabled without a stage");
  // The live view runs while idle: the camera's frames keep coming, with the paper's focus region.
  const liveFor = async (what) => {
    const before = await page.evaluate(() => ({ id: window.__bilivla.lastFrameId ?? 0, n: window.__bilivla.liveFrames }));
    const t0 = Date.now();
    await until(page, (b) => window.__bilivla.liveFrames >= b.n + 5 && window.__bilivla.lastFrameId > b.id, `live frames while ${what}`, 10_000, before);
    const after = await page.evaluate(() => ({ id: window.__bilivla.lastFrameId, n: window.__bilivla.liveFrames }));
    return { before, after, ms: Date.now() - t0 };
  };
  const idleLive = await liveFor("idle");
  check((await page.evaluate(() => window.__bilivla.focusRadiusPx)) === 44, "the 44-pixel focus region is drawn");
  say("idle-live", idleLive);

  // 2. Stage button → the edge's stage; enable → autonomous.
  await page.click("#stage-entry");
  await until(page, () => window.__bilivla.status.state.stage === "entry", "stage entry on the page");
  say("stage", { stage: "entry", t_ms: Date.now() });
  await until(page, () => !document.getElementById("btn-enable").disabled, "Enable enabled once a stage is set");
  await page.click("#btn-enable");
  // Autonomous, or fallback when a decision missed its deadline on this loaded machine: both step.
  await until(page, () => ["autonomous", "fallback"].includes(window.__bilivla.status.state?.mode), "autonomy");

  // 3. The live view updates: two frames, different pixels, each with its own decision's overlay.
  // frames counts the live view's too: wait for a step's frame (its seq set).
  await until(page, () => window.__bilivla.lastFrameSeq !== null, "a first step's frame", 10_000);
  const first = { seq: await page.evaluate(() => window.__bilivla.lastFrameSeq), hash: await canvasHash() };
  await until(page, (s) => window.__bilivla.lastFrameSeq > s + 1, "two more frames", 10_000, first.seq);
  await until(page, () => {
    const s = window.__bilivla.status;
    return s.step && s.step.seq === window.__bilivla.lastFrameSeq && s.step.decision;
  }, "a frame with its decision's overlay", 10_000);
  const second = { seq: await page.evaluate(() => window.__bilivla.lastFrameSeq), hash: await canvasHash() };
  check(second.seq > first.seq && second.hash !== first.hash, `the view changed (${JSON.stringify([first, second])})`);
  const stepLine = await page.textContent("#step-line");
  check(/step #\d+: \w+ [\w-]+ → executed/.test(stepLine), `step line names decision and action: ${stepLine}`);
  await page.screenshot({ path: path.join(shots, "console.png") });
  say("live", { first, second, step_line: stepLine });

  // 4. Lumen stage while autonomous.
  await page.click("#stage-lumen");
  await until(page, () => window.__bilivla.status.state.stage === "lumen", "stage lumen on the page");
  say("stage", { stage: "lumen", t_ms: Date.now() });

  // 5. The supervisor's override is unmistakable: Python kills the model server, the next step falls
  // back (backward); the page marks it over the view. Then pause, before the fallback runs out.
  await ask("kill-server");
  await until(page, () => {
    const el = document.getElementById("override");
    return !el.classList.contains("hidden") && el.textContent.includes("no server");
  }, "the SUPERVISOR OVERRIDE banner", 8000);
  const banner = await page.textContent("#override");
  check(banner.startsWith("SUPERVISOR OVERRIDE: no server → executed backward"), `override banner: ${banner}`);
  check(await page.$eval("#view", (el) => el.classList.contains("overridden")), "the view is framed red");
  await page.screenshot({ path: path.join(shots, "console-override.png") });
  say("override", { banner });
  await until(page, () => !document.getElementById("btn-pause").disabled, "Pause enabled");
  await page.click("#btn-pause");
  await edgeIs("paused", "paused");
  say("paused-live", await liveFor("paused"));

  // 6. Losing the console service: Python SIGKILLs it and checks nothing moves; the page must say so.
  errs.setAllow((t) => /WebSocket connection to .* failed|ERR_CONNECTION_REFUSED/.test(t));
  await ask("kill-console");
  await until(page, () => !document.getElementById("lost").classList.contains("hidden"), "EDGE LOST after the console died", 3000);
  const pill = await page.textContent("#link");
  check(pill.includes("CONSOLE LINK LOST"), `link pill says the console link is lost: ${pill}`);
  for (const sel of MOTION) check(await disabled(sel), `${sel} disabled while the link is lost`);
  check(!(await disabled("#estop")), "E-STOP enabled while the link is lost");
  // An E-STOP now cannot reach the edge: the page must say so, not pretend.
  await page.click("#estop");
  await until(page, () => window.__bilivla.notices.some((n) => n.text.includes("ESTOP NOT DELIVERED")), "'ESTOP NOT DELIVERED'", 3000);
  await until(page, () => document.getElementById("estop-sub").textContent.includes("NOT CONFIRMED"), "'NOT CONFIRMED' on the E-STOP", 3000);
  await ask("restart-console");
  await edgeIs("paused", "paused again after the console came back (nothing replayed)", 15_000);
  check((await page.textContent("#estop-sub")).includes("NOT CONFIRMED"), "the undelivered E-STOP is still marked");
  errs.setAllow(() => false);

  // 7. E-STOP by click.
  const pressed = Date.now();
  await page.click("#estop");
  const press = await page.evaluate(() => window.__bilivla.estops.at(-1));
  await edgeIs("estop", "MODE ESTOP on the page", 5000);
  await until(page, () => document.getElementById("estop-sub").textContent === "ACTIVE on the edge", "E-STOP ACTIVE", 2000);
  await ask("estop-clicked", { t_event_ms: press.t_ms, t_call_ms: pressed });

  // 8. Reset needs its confirmation: Cancel sends nothing, Yes resets.
  await page.click("#btn-reset");
  check(await page.isVisible("#confirm"), "the reset confirmation shows");
  check((await page.textContent("#confirm-text")).includes("ESTOP"), "the confirmation names the mode");
  await page.click("#confirm-no");
  await page.waitForTimeout(600);
  check((await status()).state.mode === "estop", "Cancel left the cart in estop");
  await page.click("#btn-reset");
  await page.click("#confirm-yes");
  await edgeIs("idle", "idle after the confirmed reset");

  // 9. The keyboard shortcut (Space) is an E-STOP too, wherever the focus is (here: on Enable, which
  // Space would otherwise press: Python checks that no enable went out).
  check(!(await disabled("#btn-enable")), "Enable enabled in idle with a stage");
  await page.focus("#btn-enable");
  await page.keyboard.press("Space");
  await edgeIs("estop", "MODE ESTOP after Space", 5000);
  check((await page.evaluate(() => window.__bilivla.estops.at(-1).via)) === "key", "the press came from the key");
  await ask("estop-key");

  // 10. Losing the edge: Python SIGKILLs it; the page shows EDGE LOST and disables motion.
  await ask("kill-edge");
  const lostAt = Date.now();
  await until(page, () => document.getElementById("link").textContent === "EDGE LOST", "EDGE LOST after the edge died", 5000);
  const lostReason = await page.textContent("#lost-reason");
  for (const sel of MOTION) check(await disabled(sel), `${sel} disabled while the edge is lost`);
  check(!(await disabled("#estop")), "E-STOP enabled while the edge is lost");
  await page.screenshot({ path: path.join(shots, "console-edge-lost.png") });
  say("edge-lost", { after_ms: Date.now() - lostAt, reason: lostReason });

  const notices = await page.evaluate(() => window.__bilivla.notices);
  say("result", { browser: browser.version(), errors: errs.errors, expected_errors: errs.expected, notices });
  return errs.errors.length ? 1 : 0;
});
