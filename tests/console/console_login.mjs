// The console's login in headless Chromium over HTTPS (tests/test_console_login.py drives it).
// Env: CONSOLE_URL (https://…), SCREENSHOT_DIR, LOGIN_TOKEN. Speaks lib.mjs's protocol.
import path from "node:path";
import { ask, runInBrowser, say, until, watchErrors } from "./lib.mjs";

const url = process.env.CONSOLE_URL;
const shots = process.env.SCREENSHOT_DIR;
const token = process.env.LOGIN_TOKEN;

await runInBrowser(async (browser) => {
  // The certificate is our own CA's (Python checks the chain against ca.pem); the browser is told to accept it.
  const context = await browser.newContext({ ignoreHTTPSErrors: true, viewport: { width: 1400, height: 980 } });
  const page = await context.newPage();
  const errs = watchErrors(page);
  page.on("framenavigated", (f) => { if (f === page.mainFrame()) console.error(`NAV ${Date.now()} ${f.url()}`); });
  page.on("request", (r) => console.error(`REQ ${Date.now()} ${r.url()}`));
  page.on("requestfinished", (r) => console.error(`DONE ${Date.now()} ${r.url()}`));
  page.on("requestfailed", (r) => console.error(`FAIL ${Date.now()} ${r.url()} ${r.failure() && r.failure().errorText}`));
  page.on("console", (m) => console.error(`CONSOLE ${m.type()} ${m.text()}`));
  page.on("websocket", (w) => { console.error(`WS ${w.url()}`); w.on("close", () => console.error("WS closed")); w.on("framereceived", () => {}); });
  const check = (ok, what) => { if (!ok) throw new Error(`check failed: ${what}`); };

  // 1. Not logged in: the login form, not the console (no E-STOP that would not work).
  await page.goto(url);
  check(await page.isVisible("#login-form"), "the login form is shown");
  check(!(await page.$("#estop")), "no console controls before the login");
  await page.screenshot({ path: path.join(shots, "console-login.png") });

  // 2. A wrong token: refused, said so, still the login page.
  errs.setAllow((t) => /status of 401/.test(t));
  await page.fill("#token", "not-the-operator-token");
  await page.click("#login-submit");
  await until(page, () => document.getElementById("login-error").textContent.includes("wrong token"), "the wrong-token message");
  check(await page.isVisible("#login-form"), "still the login form after a wrong token");
  errs.setAllow(() => false);
  say("wrong-token");

  // 3. The right token: the console, the edge on it, the E-STOP one press away.
  await page.fill("#token", token);
  await page.click("#login-submit");
  await page.waitForSelector("#estop", { timeout: 10_000 });
  // #estop is in the markup, so it is there before the page's module script (console.js and its import
  // overlay.js) has run: wait for the script before asking it anything (window.__bilivla is its own).
  await until(page, () => window.__bilivla !== undefined, "the console's script on the page after the login", 10_000);
  await until(page, () => window.__bilivla.edgeOk(), "the edge on the page after the login", 15_000);
  const cookies = await context.cookies();
  const session = cookies.find((c) => c.name === "bilivla_console_session");
  check(session && session.httpOnly && session.secure && session.sameSite === "Strict", `session cookie ${JSON.stringify(session)}`);
  await page.screenshot({ path: path.join(shots, "console-logged-in.png") });
  await page.click("#estop");
  const press = await page.evaluate(() => window.__bilivla.estops.at(-1));
  await ask("estop-clicked", { t_event_ms: press.t_ms });

  // 4. The console service restarts: the page reconnects with its cookie, no new login, E-STOP by key.
  errs.setAllow((t) => /WebSocket connection to .* failed|ERR_CONNECTION_REFUSED/.test(t));
  await ask("restart-console");
  await until(page, () => window.__bilivla.edgeOk(), "the edge on the page after the console restarted", 20_000);
  check(!(await page.$("#login-form")), "no login asked after the restart");
  errs.setAllow(() => false);
  await page.keyboard.press("Escape");
  await ask("estop-key");

  say("result", { browser: browser.version(), errors: errs.errors, expected_errors: errs.expected });
  return errs.errors.length ? 1 : 0;
});
