// Validate glTF/GLB files with the Khronos validator; print one JSON report per file, one a line.
// usage: node validate.js FILE...
const fs = require("fs");
const path = require("path");
const validator = require("gltf-validator");

async function main() {
  for (const file of process.argv.slice(2)) {
    const bytes = new Uint8Array(fs.readFileSync(file));
    const report = await validator.validateBytes(bytes, {
      uri: path.basename(file),
      maxIssues: 50,
      externalResourceFunction: (uri) =>
        Promise.resolve(new Uint8Array(fs.readFileSync(path.join(path.dirname(file), decodeURIComponent(uri))))),
    });
    const issues = report.issues;
    console.log(JSON.stringify({
      file,
      errors: issues.numErrors,
      warnings: issues.numWarnings,
      infos: issues.numInfos,
      messages: issues.messages.map((m) => `${m.severity === 0 ? "E" : m.severity === 1 ? "W" : "I"} ${m.code} ${m.pointer || ""}: ${m.message}`),
    }));
  }
}
main().catch((e) => { console.error(String(e)); process.exit(2); });
