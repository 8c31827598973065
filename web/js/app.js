// The dashboard's shell: signing in (the token is checked with GET /v1/me, which also gives
// the role that decides which controls are shown), the hash routes (#/jobs, #/jobs/<id>,
// #/upload, #/view/<job id>) and the live-stream indicator.

import { ApiError, json, setToken, token } from "./api.js";
import * as events from "./events.js";
import { showJobs } from "./jobs.js";
import { showJob } from "./job.js";
import { showUpload } from "./upload.js";
import { showViewer } from "./viewer.js";
import { session } from "./session.js";

const $ = (id) => document.getElementById(id);
let teardown = null;

async function signIn(secret) {
  setToken(secret);
  try {
    session.me = await json("/v1/me");
  } catch (error) {
    setToken(null);
    session.me = null;
    throw error;
  }
  session.canWrite = session.me.role === "uploader" || session.me.role === "admin";
  $("who-project").textContent = session.me.project.name;
  $("who-role").textContent = session.me.role;
  $("nav-upload").hidden = !session.canWrite;
  $("nav").hidden = false;
  $("who").hidden = false;
  $("sign-in").hidden = true;
  events.start();
}

function signOut() {
  events.stop();
  setToken(null);
  session.me = null;
  session.canWrite = false;
  $("nav").hidden = true;
  $("who").hidden = true;
  showSignIn();
}

function showSignIn(message = "") {
  if (teardown) teardown();
  teardown = null;
  $("view").replaceChildren();
  $("sign-in").hidden = false;
  $("sign-in-error").textContent = message;
  $("token").value = "";
  $("token").focus();
}

/** Shows the page the hash names; each page returns its teardown function. */
function route() {
  if (!session.me) return;
  if (teardown) teardown();
  teardown = null;
  const view = $("view");
  view.replaceChildren();
  const hash = location.hash.replace(/^#\/?/, "");
  const [page, id] = hash.split("/");
  for (const link of document.querySelectorAll("[data-nav]")) {
    link.toggleAttribute("aria-current", link.dataset.nav === (page || "jobs"));
  }
  if (page === "jobs" && id) teardown = showJob(view, id);
  else if (page === "view" && id) teardown = showViewer(view, id);
  else if (page === "upload") teardown = showUpload(view);
  else teardown = showJobs(view);
}

events.onStatus((status) => {
  const live = $("live");
  live.textContent = status;
  live.dataset.status = status;
});

$("sign-in-form").addEventListener("submit", async (e) => {
  e.preventDefault();
  const secret = $("token").value.trim();
  if (!secret) return;
  try {
    await signIn(secret);
    route();
  } catch (error) {
    const text = error instanceof ApiError && error.status === 401
      ? "That token is unknown or revoked."
      : `Could not sign in: ${error.message}`;
    $("sign-in-error").textContent = text;
  }
});
$("sign-out").addEventListener("click", signOut);
window.addEventListener("hashchange", route);

/** A one-time link (`#signin=<code>`, as `flyscan demo` prints): the code is traded for the
 * token at once, and dropped from the address bar and the history. */
async function redeemLink() {
  const match = /^#signin=([0-9a-f]{16,128})$/.exec(location.hash);
  if (!match) return false;
  history.replaceState(null, "", `${location.pathname}#/jobs`);
  try {
    const answer = await json(`/v1/signin-codes/${match[1]}`, { method: "POST" });
    await signIn(answer.token);
    route();
  } catch {
    showSignIn("That sign-in link was already used or has expired: sign in with a token.");
  }
  return true;
}

(async () => {
  if (await redeemLink()) return;
  const saved = token();
  if (!saved) return showSignIn();
  try {
    await signIn(saved);
    route();
  } catch {
    showSignIn("Your session ended: sign in again.");
  }
})();
