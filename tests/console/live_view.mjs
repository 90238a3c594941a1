// The console's live view in headless Chromium against the console service and a fake edge on the wire
// (tests/test_console.py): camera frames keep arriving while the edge is idle and while it is paused,
// the 44-pixel focus region is drawn, and a step's overlay is drawn only on that step's own frame.
// Env: CONSOLE_URL. Speaks lib.mjs's protocol ("wait" events where Python changes the fake edge's mode).
import { ask, runInBrowser, say, until, watchErrors } from "./lib.mjs";

await runInBrowser(async (browser) => {
  const page = await browser.newPage({ viewport: { width: 1400, height: 980 } });
  const errs = watchErrors(page);
  const liveFor = async (mode) => {
    await until(page, (m) => window.__bilivla.status?.state?.mode === m, `mode ${mode} on the page`, 15_000, mode);
    const before = await page.evaluate(() => ({ id: window.__bilivla.lastFrameId ?? 0, n: window.__bilivla.liveFrames }));
    await until(page, (b) => window.__bilivla.liveFrames >= b.n + 5 && window.__bilivla.lastFrameId > b.id,
      `five live frames while ${mode}`, 15_000, before);
    return { before, after: await page.evaluate(() => ({ id: window.__bilivla.lastFrameId, n: window.__bilivla.liveFrames })) };
  };
  await page.goto(process.env.CONSOLE_URL);
  say("idle-live", await liveFor("idle"));
  say("focus", { radius: await page.evaluate(() => window.__bilivla.focusRadiusPx) });
  await ask("pause");
  say("paused-live", await liveFor("paused"));
  // A step's frame (seq 5) and its ExecutedDecision: the decision panel shows that frame with the step.
  await ask("step");
  await until(page, () => window.__bilivla.lastFrameSeq === 5 && window.__bilivla.status?.step?.seq === 5,
    "step 5's frame and decision", 15_000);
  say("step", { info: await page.textContent("#decision-info") });
  say("result", { errors: errs.errors });
  return errs.errors.length ? 1 : 0;
});
