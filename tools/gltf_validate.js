// Validate a .glb with the Khronos glTF validator; prints {errors, warnings, messages} as JSON.
const fs = require('fs');
const validator = require('gltf-validator');
const path = process.argv[2];
const data = new Uint8Array(fs.readFileSync(path));
validator.validateBytes(data, {maxIssues: 100}).then((report) => {
  console.log(JSON.stringify({errors: report.issues.numErrors, warnings: report.issues.numWarnings, messages: report.issues.messages.slice(0, 20)}));
}).catch((e) => { console.error(e); process.exit(2); });
