#!/usr/bin/env node
// Validate one .glb/.gltf file with the Khronos glTF validator (npm package gltf-validator).
// Prints one JSON line {file, numErrors, numWarnings, numInfos, numHints, errors: [...]} and
// exits 0 when the report has no errors, 1 when it has errors, 2 on bad usage or an unreadable
// file. Usage: node scripts/validate_gltf.js path/to/model.glb
'use strict';
const fs = require('fs');
const path = require('path');

const file = process.argv[2];
if (!file) {
  console.error('usage: node scripts/validate_gltf.js FILE.glb|FILE.gltf');
  process.exit(2);
}
let validator;
try {
  validator = require('gltf-validator');
} catch (e) {
  console.error('gltf-validator is not installed (run `npm ci` at the repository root)');
  process.exit(2);
}
let bytes;
try {
  bytes = fs.readFileSync(file);
} catch (e) {
  console.error(`cannot read ${file}: ${e.message}`);
  process.exit(2);
}
const dir = path.dirname(path.resolve(file));
validator.validateBytes(new Uint8Array(bytes), {
  uri: path.basename(file),
  maxIssues: 100,
  externalResourceFunction: (uri) => new Promise((resolve, reject) => {
    fs.readFile(path.resolve(dir, decodeURIComponent(uri)), (err, data) => (err ? reject(err.toString()) : resolve(new Uint8Array(data))));
  }),
}).then((report) => {
  const issues = report.issues;
  const errors = issues.messages.filter((m) => m.severity === 0).map((m) => `${m.code} ${m.pointer || ''}: ${m.message}`);
  console.log(JSON.stringify({
    file,
    numErrors: issues.numErrors,
    numWarnings: issues.numWarnings,
    numInfos: issues.numInfos,
    numHints: issues.numHints,
    errors,
    warnings: issues.messages.filter((m) => m.severity === 1).map((m) => `${m.code} ${m.pointer || ''}: ${m.message}`),
  }));
  process.exit(issues.numErrors > 0 ? 1 : 0);
}, (err) => {
  console.error(`validator could not parse ${file}: ${err}`);
  process.exit(2);
});
