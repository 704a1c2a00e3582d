// Decodes EXT_meshopt_compression streams with the npm package `meshoptimizer`'s decoder
// (an implementation independent of geoanim's), for tests/test_glb_meshopt.py.
// usage: node meshopt_decode.mjs TOOLS_DIR jobs.json out.json
//   jobs: [{data: base64, count, stride, mode, filter}]  ->  out: [base64 | "ERROR ..."]
import fs from 'fs';
import path from 'path';
import { pathToFileURL } from 'url';

const [tools, jobsPath, outPath] = process.argv.slice(2);
const mod = await import(pathToFileURL(path.join(tools, 'node_modules', 'meshoptimizer', 'meshopt_decoder.mjs')).href);
const { MeshoptDecoder } = mod;
await MeshoptDecoder.ready;
const out = [];
for (const j of JSON.parse(fs.readFileSync(jobsPath, 'utf8'))) {
  const src = new Uint8Array(Buffer.from(j.data, 'base64'));
  const dst = new Uint8Array(j.count * j.stride);
  try {
    MeshoptDecoder.decodeGltfBuffer(dst, j.count, j.stride, src, j.mode, j.filter || 'NONE');
    out.push(Buffer.from(dst).toString('base64'));
  } catch (e) {
    out.push('ERROR ' + String(e && e.message || e));
  }
}
fs.writeFileSync(outPath, JSON.stringify(out));
