// The console in a real headless Chromium (driven by playwright-core), as an operator uses it:
// sign in, create an environment, import its datasets, upload its scene, start a retrain and
// watch it finish, train a second version, activate it and roll back to the older one, localize a
// dropped image; then a reader key sees every changing button disabled and the API refuses it.
// Screenshots of each page at 1280×800 go to SHOTS. Run by tests/console.rs:
//
//   node e2e.mjs BASE ADMIN_KEY READER_KEY DATA_DIR SHOTS NODE_MODULES
import path from "node:path";

const [, , base, adminKey, readerKey, data, shots, modules] = process.argv;
const { chromium } = await import(path.join(modules, "playwright-core", "index.mjs"));
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
  args: ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
    "--disable-component-update", "--disable-sync"],
});
const steps = [];
const step = (s) => { steps.push(s); console.error(`step: ${s}`); };
const errors = [];
async function session(key) {
  const context = await browser.newContext({ viewport: { width: 1280, height: 800 } });
  const page = await context.newPage();
  page.on("pageerror", (e) => errors.push(String(e)));
  page.on("dialog", (d) => d.accept());
  // Nothing but this server: any other origin is a failure.
  await page.route("**/*", (r) => (r.request().url().startsWith(base) ? r.continue() : (errors.push(`outside request ${r.request().url()}`), r.abort())));
  await page.goto(`${base}/console`);
  await page.fill("#key", key);
  await page.click("#login-form button[type=submit]");
  await page.waitForSelector("h2:text('Environments')");
  return { context, page };
}
const shot = (page, name) => page.screenshot({ path: path.join(shots, `${name}.png`) });

try {
  const { page } = await session(adminKey);
  step("signed in");
  await page.fill("#create-env input[name=name]", "yard");
  await page.fill("#create-env input[name=description]", "console e2e");
  await page.click("#create-env button");
  await page.waitForSelector("h2:text('Environment yard')");
  step("created an environment");
  await page.fill("#edit-env input[name=description]", "console e2e, edited");
  await page.fill("#edit-env input[name=lat]", "47.3769");
  await page.fill("#edit-env input[name=lon]", "8.5417");
  await page.click("#edit-env button");
  await page.waitForSelector("p.ok:text('saved')");
  step("edited the environment");

  await page.selectOption("#import-split", "train");
  await page.setInputFiles("#import-file", path.join(data, "train.tar"));
  await page.waitForSelector("#import-result .ok:has-text('imported 16')");
  await page.waitForSelector("p:has-text('16 real')");
  await page.selectOption("#import-split", "test");
  await page.setInputFiles("#import-file", path.join(data, "test.tar"));
  await page.waitForSelector("#import-result .ok:has-text('imported 4')");
  await page.waitForSelector("p:has-text('20 real')");
  step("imported the datasets");
  // A bad archive: the API's error, as it words it.
  await page.setInputFiles("#import-file", { name: "bad.tar", mimeType: "application/x-tar", buffer: Buffer.from("not a tar") });
  await page.waitForSelector("#import-result .error");
  step("showed an import error");

  await page.setInputFiles("#scene-file", path.join(data, "scene.zip"));
  await page.waitForSelector("#scene-result .ok:has-text('scene stored')");
  await page.reload();
  await page.waitForSelector("#scene-status:has-text('current scene: zip')");
  await page.waitForSelector("svg.cams #footprint");
  step("uploaded the scene");

  const startJob = async (kind) => {
    await page.selectOption("#retrain select[name=kind]", kind);
    await page.fill("#retrain input[name=count]", "8");
    await page.fill("#retrain input[name=width]", "48");
    await page.selectOption("#retrain select[name=mode]", "head");
    await page.fill("#retrain input[name=epochs]", "3");
    await page.fill("#retrain input[name=input]", "48x36");
    await page.fill("#retrain input[name=batch]", "8");
    await page.click("#retrain button[type=submit]");
    const text = await (await page.waitForSelector("#retrain-result .ok")).textContent();
    return Number(/job (\d+)/.exec(text)[1]);
  };
  const watch = async (id) => {
    await page.goto(`${base}/console#/jobs`);
    await page.waitForSelector(`#jobs tr[data-job='${id}'][data-status='succeeded']`, { timeout: 240000 });
  };
  const retrain = await startJob("retrain");
  await watch(retrain);
  step(`retrain job ${retrain} succeeded`);
  await shot(page, "jobs");
  await page.goto(`${base}/console#/env/yard`);
  await page.waitForSelector("#models tr[data-version='1'] td:text-is('active')");
  // The new version's plots and the rendered views, fetched with the key and drawn.
  const drawn = async (sel) => page.waitForFunction((s) => {
    const imgs = [...document.querySelectorAll(s)];
    return imgs.length > 0 && imgs.every((i) => i.complete && i.naturalWidth > 0) ? imgs.length : 0;
  }, sel, { timeout: 30000 });
  const nPlots = await (await drawn("#plots img")).jsonValue();
  const nRendered = await (await drawn("#gallery-rendered img")).jsonValue();
  await (await drawn("#gallery-real img")).jsonValue();
  await page.locator("#plots").scrollIntoViewIfNeeded();
  await shot(page, "models");
  step(`saw ${nPlots} plots of v1 and ${nRendered} rendered views`);
  const train = await startJob("train");
  await watch(train);
  await page.goto(`${base}/console#/env/yard`);
  await page.waitForSelector("#models tr[data-version='2']");
  await page.click("#models tr[data-version='2'] button");
  await page.waitForSelector("#models tr[data-version='2'] td:text-is('active')");
  await page.click("#models tr[data-version='1'] button");
  await page.waitForSelector("#models tr[data-version='1'] td:text-is('active')");
  step("activated version 2, then rolled back to version 1");
  await page.waitForSelector("#compare table");
  await shot(page, "environment");

  await page.goto(`${base}/console#/environments`);
  await page.waitForSelector("td a:text('yard')");
  await shot(page, "environments");

  // Accessible and responsive: every control of each page has a label, and at a tablet's width
  // (768 px) no page scrolls sideways.
  const unlabelled = [];
  for (const hash of ["#/environments", "#/env/yard", "#/jobs", "#/try"]) {
    for (const width of [1280, 768]) {
      await page.setViewportSize({ width, height: 1024 });
      await page.goto(`${base}/console${hash}`);
      await page.waitForSelector("#view h2");
      const found = await page.evaluate(() => ({
        overflow: document.documentElement.scrollWidth - window.innerWidth,
        unlabelled: [...document.querySelectorAll("input, select, textarea")]
          .filter((e) => e.type !== "hidden" && !e.closest("[hidden]"))
          .filter((e) => !(e.labels && e.labels.length) && !e.getAttribute("aria-label"))
          .map((e) => e.outerHTML.slice(0, 80)),
      }));
      if (found.overflow > 0) throw new Error(`${hash} at ${width} px scrolls sideways by ${found.overflow} px`);
      unlabelled.push(...found.unlabelled.map((u) => `${hash}: ${u}`));
    }
  }
  if (unlabelled.length) throw new Error(`controls without a label: ${unlabelled.join("; ")}`);
  await page.setViewportSize({ width: 1280, height: 800 });
  step("every control labelled; no sideways scrolling at 768 px");

  await page.goto(`${base}/console#/try`);
  await page.selectOption("#try-env", "yard");
  await page.setInputFiles("#try-file", path.join(data, "image.jpg"));
  await page.waitForSelector("#try-position");
  const pos = await page.textContent("#try-position");
  await shot(page, "try");
  step(`localized a dropped image: ${pos}`);

  // A reader key: sees, cannot change; the API refuses it anyway.
  const reader = await session(readerKey);
  await reader.page.goto(`${base}/console#/env/yard`);
  await reader.page.waitForSelector("#models");
  const buttons = await reader.page.$$eval("[data-write]", (els) => els.map((e) => e.disabled));
  if (!buttons.length || buttons.some((d) => !d)) throw new Error(`reader buttons: ${JSON.stringify(buttons)}`);
  const refused = await reader.page.evaluate(async (key) => (await fetch("/v1/environments", {
    method: "POST", headers: { Authorization: `Bearer ${key}`, "Content-Type": "application/json" }, body: '{"name":"nope"}',
  })).status, readerKey);
  if (refused !== 403) throw new Error(`a reader creating an environment got ${refused}`);
  await shot(reader.page, "reader");
  step(`reader: ${buttons.length} buttons disabled, POST refused with 403`);
  if (errors.length) throw new Error(`page errors: ${errors.join("; ")}`);
  console.log(JSON.stringify({ ok: true, steps }));
} catch (e) {
  console.log(JSON.stringify({ ok: false, steps, error: String(e && e.stack || e), errors }));
  process.exitCode = 1;
} finally {
  await browser.close();
}
