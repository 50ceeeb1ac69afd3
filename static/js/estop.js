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
  $("#fault-ack").addEventListener("click", async () => {
    const msg = $("#fault-ack-msg");
    msg.textContent = "";
    try {
      await post("/api/resume");
    } catch (e) {
      showError($("#fault-banner"), e, msg);
    }
  });
}
