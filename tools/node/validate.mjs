// Print the Khronos glTF-Validator's report of a .glb or .gltf as JSON on stdout.
//
//   node tools/node/validate.mjs MODEL.glb [--max-issues N]
//
// External resources (a .gltf's .bin and .png files) are read relative to the
// file. Exit 0 when a report was written (whatever it says), 2 when the file
// cannot be read: the caller judges the report (tests/test_export.py).
import { readFile } from "node:fs/promises";
import path from "node:path";
import validator from "gltf-validator";

const args = process.argv.slice(2);
const file = args.find((a) => !a.startsWith("--"));
const mi = args.indexOf("--max-issues");
const maxIssues = mi >= 0 ? Number(args[mi + 1]) : 0;  // 0: every issue
if (!file) {
  console.error("usage: node validate.mjs FILE.glb|FILE.gltf [--max-issues N]");
  process.exit(64);
}
let bytes;
try {
  bytes = new Uint8Array(await readFile(file));
} catch (e) {
  console.error(`validate.mjs: ${file}: ${e.message}`);
  process.exit(2);
}
const report = await validator.validateBytes(bytes, {
  uri: path.basename(file),
  maxIssues,
  externalResourceFunction: async (uri) =>
    new Uint8Array(await readFile(path.resolve(path.dirname(file), decodeURIComponent(uri)))),
});
process.stdout.write(JSON.stringify(report, null, 1) + "\n");
