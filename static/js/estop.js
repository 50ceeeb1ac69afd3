// The emergency stop and the fault acknowledgement, the same on every page: the E-STOP button
// and Esc (captured, so focus in a text field cannot swallow it) vent at once; the fault
// banner's button re-arms through /api/resume.
import { post } from "./api.js";
import { $, showError } from "./ui.js";

export async function estop() {
  const b = $("#estop");
  b.classList.add("pressed");
  try {
    await post("/api/estop");
  } catch (e) {
    // Stay loud: an e-stop that did not reach the server must be obvious.
    $("#fault-banner").hidden = false;
    $("#fault-title").textContent = "E-STOP NOT DELIVERED";
    $("#fault-reason").textContent = `${e.message} — vent the supply by hand`;
  } finally {
    setTimeout(() => b.classList.remove("pressed"), 300);
  }
}

export function wireEmergencyStop() {
  $("#estop").addEventListener("click", estop);
  window.addEventListener("keydown", (e) => {
    if (e.key === "Escape" && !e.repeat) { e.preventDefault(); estop(); }
  }, true);
  // Said at once and kept until the banner goes: the first click once seemed to do nothing
  // (the request was slow on a loaded box, or it re-armed into a fault that latched again, and
  // nothing on the page said which). ``window.softarmAcks`` keeps each click's times and
  // answer for the browser tests and for whoever asks "did it take my click?".
  const acks = (window.softarmAcks = []);
  $("#fault-ack").addEventListener("click", async () => {
    const msg = $("#fault-ack-msg");
    const btn = $("#fault-ack");
    const ack = { clicked: performance.now(), answered: null, status: null };
    acks.push(ack);
    btn.disabled = true;
    msg.textContent = "re-arming…";
    try {
      await post("/api/resume");
      ack.status = 200;
      msg.textContent = "re-armed; waiting for the loop to say so";
    } catch (e) {
      ack.status = e.status ?? 0;
      showError($("#fault-banner"), e, msg);
    } finally {
      ack.answered = performance.now();
      btn.disabled = false;
    }
  });
  // A banner shown again (a new fault) starts with no old message.
  new MutationObserver(() => {
    if ($("#fault-banner").hidden) $("#fault-ack-msg").textContent = "";
  }).observe($("#fault-banner"), { attributes: true, attributeFilter: ["hidden"] });
}
