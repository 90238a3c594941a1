// The console with a cart whose actual position is unknown (a drive not fresh): the joint rows say
// "actual UNKNOWN", draw no actual marker, and never show a number for it. CONSOLE_URL is the page.
import { done, launch, say, until, watchErrors } from "./lib.mjs";

const browser = await launch();
let code = 0;
try {
  const page = await browser.newPage();
  const problems = watchErrors(page);
  await page.goto(process.env.CONSOLE_URL);
  await until(page, () => window.__bilivla && window.__bilivla.status && window.__bilivla.status.state,
    "an EdgeState");
  await page.waitForTimeout(500); // the page renders every 200 ms
  const rows = await page.$$eval(".joint", (els) => els.map((el) => ({
    text: el.querySelector(".val").textContent,
    unknown: el.classList.contains("unknown"),
    marker: el.querySelector(".act").style.display,
  })));
  say("result", { rows, errors: problems.errors });
} catch (err) {
  say("error", { message: String(err) });
  code = 1;
} finally {
  await browser.close();
}
done(code);
