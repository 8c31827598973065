// Drives the flyscan tus server with tus-js-client (Node), as the Rust test tus_clients.rs
// asks: node tusjs_client.js DIRECT_ENDPOINT CUTTING_ENDPOINT TOKEN FILE SHA256
// Prints one JSON object naming the uploads made, for the test to check on the server.
"use strict";
const fs = require("fs");
const tus = require("tus-js-client");

const [direct, cutting, token, file, sha256] = process.argv.slice(2);
const data = fs.readFileSync(file);
const headers = { Authorization: `Bearer ${token}` };
const metadata = { filename: "scan.e57", filetype: "application/octet-stream", sha256 };

// Starts an upload and resolves with it when it succeeds (rejects with its error).
function run(options) {
  return new Promise((resolve, reject) => {
    const upload = new tus.Upload(data, {
      headers,
      metadata,
      chunkSize: 256 * 1024,
      retryDelays: null,
      ...options,
      onSuccess: () => resolve(upload),
      onError: (error) => reject(Object.assign(error, { upload })),
    });
    upload.start();
  });
}

async function main() {
  const out = {};
  // Plain chunked upload; the first chunk goes with the POST (creation-with-upload).
  out.full = (await run({ endpoint: direct, uploadDataDuringCreation: true })).url;
  // POST + X-HTTP-Method-Override: PATCH (tus core).
  out.override = (await run({ endpoint: direct, overridePatchMethod: true })).url;

  // A connection cut part-way: the upload fails, then a new Upload resumes at the server's
  // offset (HEAD) and finishes.
  let cutUrl = null;
  try {
    await run({ endpoint: cutting, chunkSize: 300 * 1024 });
    throw new Error("the cutting proxy did not cut the upload");
  } catch (error) {
    if (!error.upload || !error.upload.url) throw error;
    cutUrl = error.upload.url;
  }
  // The last HEAD before the upload goes on names where it resumed (an earlier one may
  // come before the server has stored what arrived of the cut request; the PATCH that
  // follows it gets a 409 and the client asks again).
  let resumedFrom = null;
  await run({
    endpoint: cutting,
    uploadUrl: cutUrl,
    chunkSize: 300 * 1024,
    retryDelays: [200, 500, 1000, 2000],
    onAfterResponse: (req, res) => {
      if (req.getMethod() === "HEAD") {
        resumedFrom = Number(res.getHeader("Upload-Offset"));
      }
    },
  });
  out.resumed = { url: cutUrl, from: resumedFrom };

  // Termination: abort(true) after the first chunk deletes the upload on the server.
  out.terminated = await new Promise((resolve, reject) => {
    const upload = new tus.Upload(data, {
      endpoint: direct,
      headers,
      metadata,
      chunkSize: 256 * 1024,
      retryDelays: null,
      onChunkComplete: () => {
        upload.abort(true).then(() => resolve(upload.url), reject);
      },
      onSuccess: () => reject(new Error("finished before it was terminated")),
      onError: reject,
    });
    upload.start();
  });
  process.stdout.write(JSON.stringify(out) + "\n");
}

main().catch((error) => {
  process.stderr.write(`tus-js-client: ${error && error.stack ? error.stack : error}\n`);
  process.exit(1);
});
