// Drives headless Chromium (Debian's, via playwright-core) to the page index.html
// for each URL given and writes window.geoanimResult of each as JSON lines.
// Usage: node run.cjs TOOLS_DIR CHROMIUM USER_DATA_DIR OUT.jsonl URL...
'use strict';
const path = require('path');
const fs = require('fs');
const [tools, exe, userData, outFile, ...urls] = process.argv.slice(2);
const { chromium } = require(path.join(tools, 'node_modules', 'playwright-core'));

(async () => {
  const context = await chromium.launchPersistentContext(userData, {
    executablePath: exe,
    headless: true,
    args: ['--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
           '--disable-background-networking', '--disable-component-update', '--disable-sync'],
  });
  const lines = [];
  try {
    for (const url of urls) {
      const page = await context.newPage();
      const logs = [];
      page.on('console', (m) => logs.push(m.type() + ': ' + m.text()));
      page.on('pageerror', (e) => logs.push('pageerror: ' + e.message));
      await page.goto(url);
      let res;
      try {
        await page.waitForFunction(() => window.geoanimResult !== undefined, null, { timeout: 120000 });
        res = await page.evaluate(() => window.geoanimResult);
      } catch (e) {
        res = { error: 'timed out waiting for the page: ' + e.message };
      }
      res.url = url;
      res.console = logs;
      lines.push(JSON.stringify(res));
      await page.close();
    }
  } finally {
    await context.close();
  }
  fs.writeFileSync(outFile, lines.join('\n') + '\n');
})().catch((e) => { console.error(e && e.stack || e); process.exit(1); });
