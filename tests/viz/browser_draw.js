// Drive the inspector's default view in headless Chromium, as a person would on first opening it:
//   1. screenshot with the default layer on; 2. untick the layer, screenshot; tick it again;
//   3. click the ground four times (the first click must already count), press "save", screenshot.
// Usage: node browser_draw.js URL SHOT_ON.png SHOT_OFF.png SHOT_DRAWN.png CHROMIUM_PATH LAYER_NAME
// (NODE_PATH must hold playwright-core). Prints {"clicks": n, "toggled": bool} as its last line.
const { chromium } = require('playwright-core');
const fs = require('fs'); const os = require('os'); const path = require('path');
(async () => {
  const [url, shotOn, shotOff, shotDrawn, exe, layer] = process.argv.slice(2);
  const ctx = await chromium.launchPersistentContext(fs.mkdtempSync(path.join(os.tmpdir(), 'creste-pw-')), {
    executablePath: exe, headless: true, viewport: { width: 1100, height: 800 },
    args: ['--no-sandbox', '--disable-gpu', '--disable-quic', '--disable-background-networking',
           '--disable-component-update', '--disable-sync', '--no-first-run'] });
  ctx.setDefaultTimeout(90000);
  const page = await ctx.newPage();
  await page.goto(url);
  const canvas = await page.waitForSelector('canvas', { timeout: 120000 });
  await page.getByText('save as counterfactual').waitFor({ timeout: 120000 });
  // The layer's checkbox (its label is exactly the layer name) and its legend (shown while it is ticked).
  const label = page.getByText(layer, { exact: true }).first();
  await label.waitFor({ timeout: 120000 });
  await page.waitForTimeout(8000);  // software WebGL: let the scene fade in and the textures load
  const box = await canvas.boundingBox();
  await page.screenshot({ path: shotOn });
  // Untick the layer, then tick it again (clicking the label toggles the checkbox it belongs to).
  await label.click();
  await page.waitForTimeout(4000);
  await page.screenshot({ path: shotOff });
  await label.click();
  await page.waitForTimeout(3000);
  // The ground ahead of the robot: the lower middle of the view (the GUI panel sits at the top right).
  const pts = [[0.47, 0.64], [0.44, 0.57], [0.43, 0.51], [0.46, 0.46]];
  let clicks = 0;
  for (const [fx, fy] of pts) {
    await page.mouse.click(box.x + fx * box.width, box.y + fy * box.height);
    clicks += 1;
    await page.waitForTimeout(1000);
  }
  await page.waitForTimeout(1500);
  await page.getByText('save as counterfactual').click();
  await page.waitForTimeout(3000);
  await page.screenshot({ path: shotDrawn });
  await ctx.close();
  console.log(JSON.stringify({ clicks }));
})().catch((e) => { console.error(e); process.exit(1); });
