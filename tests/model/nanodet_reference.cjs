// The reference runtime for the COCO detector's parity test (tests/model/test_coco_detector.py):
// TF.js itself, on its pure-JS CPU backend, running the npm package's NanoDet graph model.
//
//   node nanodet_reference.cjs TFJS_DIR MODEL_DIR INPUT.bin COUNT OUT.json
//
// TFJS_DIR: where `make test-deps` installed @tensorflow/tfjs-{core,backend-cpu,converter};
// MODEL_DIR: nanodet.json + nanodet.bin; INPUT.bin: COUNT × 3 × 416 × 416 little-endian float32
// (the inputs the torch module got). Writes {name: {shape, data}} per output and input, every
// graph output in the signature's names (Identity:0 ... Identity_5:0).
"use strict";
const fs = require("fs");
const path = require("path");

const [tfjsDir, modelDir, inputPath, countText, outPath] = process.argv.slice(2);
const modules = path.join(tfjsDir, "node_modules", "@tensorflow");
const tf = require(path.join(modules, "tfjs-core"));
require(path.join(modules, "tfjs-backend-cpu"));
const converter = require(path.join(modules, "tfjs-converter"));

async function main() {
  await tf.setBackend("cpu");
  const spec = JSON.parse(fs.readFileSync(path.join(modelDir, "nanodet.json"), "utf8"));
  const shards = spec.weightsManifest.flatMap((group) => group.paths);
  const bytes = Buffer.concat(shards.map((p) => fs.readFileSync(path.join(modelDir, p))));
  const weightData = bytes.buffer.slice(bytes.byteOffset, bytes.byteOffset + bytes.length);
  const handler = tf.io.fromMemory({
    modelTopology: spec.modelTopology,
    weightSpecs: spec.weightsManifest.flatMap((group) => group.weights),
    weightData,
    format: spec.format,
    generatedBy: spec.generatedBy,
    convertedBy: spec.convertedBy,
    signature: spec.signature,
  });
  const model = await converter.loadGraphModel(handler);
  const count = Number(countText);
  const raw = fs.readFileSync(inputPath);
  const floats = new Float32Array(raw.buffer, raw.byteOffset, raw.length / 4);
  const side = 416 * 416 * 3;
  if (floats.length !== count * side) throw new Error(`${inputPath}: ${floats.length} floats`);
  const names = Object.keys(spec.signature.outputs);
  const results = [];
  for (let i = 0; i < count; i++) {
    const input = tf.tensor4d(floats.subarray(i * side, (i + 1) * side), [1, 3, 416, 416]);
    const outputs = model.execute(input, names);
    const entry = {};
    for (let k = 0; k < names.length; k++) {
      entry[names[k]] = { shape: outputs[k].shape, data: Array.from(outputs[k].dataSync()) };
    }
    results.push(entry);
    tf.dispose([input, ...outputs]);
  }
  fs.writeFileSync(outPath, JSON.stringify({ backend: tf.getBackend(), version: tf.version_core, results }));
}

main().catch((err) => {
  console.error(err);
  process.exit(1);
});
