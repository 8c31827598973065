"""Drives the flyscan tus server with tuspy, as the Rust test tus_clients.rs asks:
python3 tuspy_client.py DIRECT_ENDPOINT CUTTING_ENDPOINT TOKEN FILE SHA256
Prints one JSON object naming the uploads made, for the test to check on the server."""

import json
import sys

from tusclient import client as tus_client
from tusclient.exceptions import TusCommunicationError, TusUploadFailed

direct, cutting, token, path, sha256 = sys.argv[1:6]
headers = {"Authorization": f"Bearer {token}"}
metadata = {"filename": "scan.e57", "sha256": sha256}
CHUNK = 256 * 1024


def uploader(endpoint, **kwargs):
    client = tus_client.TusClient(endpoint, headers=headers)
    return client.uploader(
        path, chunk_size=CHUNK, metadata=metadata, upload_checksum=True, **kwargs
    )


out = {}
# Chunked, each chunk with Upload-Checksum (sha1).
full = uploader(direct)
full.upload()
out["full"] = full.url

# A connection cut part-way, then a new uploader resumes at the server's offset.
cut = uploader(cutting)
try:
    cut.upload()
    sys.exit("the cutting proxy did not cut the upload")
except (TusCommunicationError, TusUploadFailed, OSError) as error:
    print(f"cut as planned: {error}", file=sys.stderr)
if not cut.url:
    sys.exit("the upload was cut before it was created")
resume = uploader(cutting, url=cut.url, retries=5, retry_delay=1)
resumed_from = resume.offset
resume.upload()
out["resumed"] = {"url": cut.url, "from": resumed_from}

# Upload-Metadata with no pairs (tuspy sends an empty header) and a one-chunk file.
bare = tus_client.TusClient(direct, headers=headers).uploader(path, chunk_size=1 << 30)
bare.upload()
out["bare"] = bare.url
print(json.dumps(out))
