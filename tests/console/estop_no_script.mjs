// The console's E-STOP before (or without) its script, in headless Chromium against the console service
// and a fake edge on the wire (tests/test_console.py):
// 1. console.js blocked: a click on E-STOP posts the page's form (POST /api/estop) and comes back to the
//    page; Python checks that exactly one estop reached the edge and answers;
// 2. console.js loaded: a click is sent over the WebSocket once and the form does not post as well.
// Env: CONSOLE_URL. Speaks lib.mjs's protocol.
import { ask, runInBrowser, say, until, watchErrors } from "./lib.mjs";

await runInBrowser(async (browser) => {
  const bare = await browser.newPage();
  const bareErrs = watchErrors(bare);
  // The blocked script, on purpose (its request fails, and Chromium logs the failed load).
  bareErrs.setAllow((text) => text.includes("console.js") || text.endsWith("net::ERR_FAILED"));
  await bare.route("**/static/console.js", (route) => route.abort());
  await bare.goto(process.env.CONSOLE_URL);
  const scripted = await bare.evaluate(() => window.__bilivla !== undefined);
  const posted = bare.waitForResponse((r) => r.url().endsWith("/api/estop") && r.request().method() === "POST");
  await bare.click("#estop");
  const reply = await posted;
  await bare.waitForURL((url) => url.search === "?estop=sent");
  say("form", { scripted, status: reply.status(), url: bare.url() });
  await ask("form-seen");
  await bare.close();

  const page = await browser.newPage();
  const errs = watchErrors(page);
  let formPosts = 0;
  page.on("request", (r) => { if (r.url().endsWith("/api/estop")) formPosts += 1; });
  await page.goto(process.env.CONSOLE_URL);
  await until(page, () => window.__bilivla.wsOpen && window.__bilivla.status?.state, "the page's link up", 15_000);
  await page.click("#estop");
  await until(page, () => window.__bilivla.estops.length === 1, "the press sent", 5_000);
  await page.waitForTimeout(500); // a form post would have left by now
  say("scripted", { via: await page.evaluate(() => window.__bilivla.estops.map((e) => e.via)), formPosts, url: page.url() });
  await ask("scripted-seen");
  say("result", { errors: [...bareErrs.errors, ...errs.errors] });
  return bareErrs.errors.length || errs.errors.length ? 1 : 0;
});
