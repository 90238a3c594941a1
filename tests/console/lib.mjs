// Shared by the console's browser scripts: Debian's Chromium through playwright-core (no browser
// download: executablePath), console-error collection, and a line protocol with the Python side.
//   stdout: one JSON object per line ({"event": …}); stdin: one word per line from Python.
import { createRequire } from "node:module";
import path from "node:path";
import readline from "node:readline";
import { fileURLToPath } from "node:url";

const here = path.dirname(fileURLToPath(import.meta.url));
const repo = path.resolve(here, "..", "..");
const require = createRequire(import.meta.url);

export function playwright() {
  const where = process.env.BILIVLA_PLAYWRIGHT_CORE || path.join(repo, ".browser", "node_modules", "playwright-core");
  return require(where);
}

// Flags this closed network needs (see the machine notes): no background connections, no QUIC.
export const CHROMIUM_ARGS = [
  "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
  "--disable-component-update", "--disable-sync", "--disable-dev-shm-usage",
];

export async function launch() {
  const { chromium } = playwright();
  return chromium.launch({
    executablePath: process.env.BILIVLA_CHROMIUM || "/usr/bin/chromium",
    headless: true,
    args: CHROMIUM_ARGS,
  });
}

export function say(event, fields = {}) {
  process.stdout.write(JSON.stringify({ event, ...fields }) + "\n");
}

const lines = readline.createInterface({ input: process.stdin });
const queued = [];
const waiters = [];
lines.on("line", (line) => {
  const w = waiters.shift();
  if (w) w(line.trim()); else queued.push(line.trim());
});

/** Tell Python we are at `name` and wait for its answer line. */
export function ask(name, fields = {}) {
  say("wait", { name, ...fields });
  return new Promise((resolve) => {
    const line = queued.shift();
    if (line !== undefined) resolve(line); else waiters.push(resolve);
  });
}

export function done(code) {
  lines.close();
  process.exit(code);
}

/** Console errors and page errors of `page`; `allow(text)` marks expected ones (kept apart). */
export function watchErrors(page) {
  const errors = [];
  const expected = [];
  let allow = () => false;
  const add = (text) => (allow(text) ? expected : errors).push(text);
  page.on("console", (msg) => { if (msg.type() === "error") add(`console: ${msg.text()}`); });
  page.on("pageerror", (err) => add(`pageerror: ${err.message}`));
  page.on("requestfailed", (req) => add(`requestfailed: ${req.url()} ${req.failure()?.errorText}`));
  return { errors, expected, setAllow: (fn) => { allow = fn; } };
}

/** Wait until `fn(window.__bilivla)` is true in the page. A predicate that throws (e.g. it reads
 * window.__bilivla before the console's module script has run) ends the wait at once: the error says
 * so, and only a real timeout is reported as one. */
export async function until(page, fn, what, timeout = 10_000, arg = null) {
  try {
    await page.waitForFunction(fn, arg, { timeout, polling: 10 });
  } catch (err) {
    const why = err && err.name === "TimeoutError"
      ? `timed out after ${timeout} ms`
      : `failed (${String((err && err.message) || err).split("\n")[0]})`;
    const snap = await page.evaluate(() => {
      const d = window.__bilivla;
      if (!d) return "no console script on the page";
      return JSON.stringify({
        edge: d.status && d.status.edge, state: d.status && d.status.state, wsOpen: d.wsOpen,
        wsOpens: d.wsOpens, wsCloses: d.wsCloses, messages: d.messages, t_ms: Math.round(performance.now()),
      });
    }).catch((e) => `? (${e})`);
    throw new Error(`${why} waiting for ${what} (page status: ${snap})`);
  }
}

/** Run `body(browser)` in a launched browser: its result event and exit code, or "failed" with the error. */
export async function runInBrowser(body) {
  let code = 0;
  const browser = await launch();
  try {
    code = (await body(browser)) ?? 0;
  } catch (err) {
    say("failed", { error: String(err && err.stack ? err.stack : err) });
    code = 1;
  } finally {
    await browser.close();
  }
  done(code);
}
