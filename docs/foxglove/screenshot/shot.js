// node shot.js URL OUT.png WAIT_MS: open URL in headless Chromium, wait, take a screenshot.
const { chromium } = require("playwright-core");

(async () => {
  const [url, out, waitMs] = process.argv.slice(2);
  const browser = await chromium.launch({ executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
                                          args: ["--no-sandbox"] });
  const page = await browser.newPage({ viewport: { width: 1600, height: 1000 } });
  page.on("pageerror", (e) => console.log("pageerror:", String(e).slice(0, 300)));
  await page.goto(url);
  await page.waitForTimeout(Number(waitMs));
  await page.screenshot({ path: out });
  await browser.close();
})();
