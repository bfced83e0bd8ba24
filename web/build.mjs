// Build the viewer without a bundler: copy the page, its script and three.js's ES module
// build (plus OrbitControls) into dist/, wired up by the page's import map.
// `occlude serve` serves dist/ (it loads the folder once at start).
import { cpSync, mkdirSync, rmSync, existsSync, readFileSync } from 'node:fs';
import { dirname, join } from 'node:path';
import { fileURLToPath } from 'node:url';

const here = dirname(fileURLToPath(import.meta.url));
const three = join(here, 'node_modules', 'three');
if (!existsSync(join(three, 'build', 'three.module.js'))) {
  console.error('three.js is not installed: run `npm ci` in web/ first');
  process.exit(1);
}
const dist = join(here, 'dist');
rmSync(dist, { recursive: true, force: true });
mkdirSync(join(dist, 'vendor'), { recursive: true });
for (const f of ['index.html', 'main.js', 'protocol.js', 'style.css']) {
  cpSync(join(here, 'src', f), join(dist, f));
}
// three.module.js imports ./three.core.js (r17x and later); copy both when present.
for (const f of ['three.module.js', 'three.core.js']) {
  const p = join(three, 'build', f);
  if (existsSync(p)) cpSync(p, join(dist, 'vendor', f));
}
cpSync(join(three, 'examples', 'jsm', 'controls', 'OrbitControls.js'), join(dist, 'vendor', 'OrbitControls.js'));
cpSync(join(three, 'LICENSE'), join(dist, 'vendor', 'THREE-LICENSE'));
const version = JSON.parse(readFileSync(join(three, 'package.json'), 'utf8')).version;
console.log(`web/dist built (three.js ${version})`);
