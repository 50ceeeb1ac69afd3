// The telemetry websocket: reconnect with backoff, stale detection, one callback per message type.

export class Telemetry {
  constructor({ token, onSnapshot, onEvent, onStatus }) {
    this.token = token;
    this.onSnapshot = onSnapshot;
    this.onEvent = onEvent;
    this.onStatus = onStatus;
    this.ws = null;
    this.backoffMs = 500;
    this.lastMessageAt = 0;
    this.everConnected = false;
    this.connects = 0;
    this.status = "offline";
    this.closedByUs = false;
    this.staleTimer = setInterval(() => this.checkStale(), 500);
  }

  url() {
    const proto = window.location.protocol === "https:" ? "wss:" : "ws:";
    return `${proto}//${window.location.host}/ws/telemetry?token=${encodeURIComponent(this.token)}`;
  }

  setStatus(status, detail) {
    if (status === this.status && !detail) return;
    this.status = status;
    this.onStatus(status, detail);
  }

  connect() {
    this.closedByUs = false;
    this.setStatus(this.everConnected ? "reconnecting" : "connecting");
    let ws;
    try {
      ws = new WebSocket(this.url());
    } catch (e) {
      this.scheduleReconnect();
      return;
    }
    this.ws = ws;
    ws.onopen = () => {
      this.backoffMs = 500;
      this.lastMessageAt = performance.now();
      const reconnected = this.everConnected;
      this.everConnected = true;
      this.connects += 1;
      this.setStatus("connected", { reconnected });
    };
    ws.onmessage = (ev) => {
      this.lastMessageAt = performance.now();
      if (this.status === "stale") this.setStatus("connected");
      let msg;
      try { msg = JSON.parse(ev.data); } catch { return; }
      if (msg.type === "snapshot") this.onSnapshot(msg);
      else if (msg.type === "event") this.onEvent(msg);
    };
    ws.onclose = (ev) => {
      if (this.ws !== ws) return;
      this.ws = null;
      if (this.closedByUs) return;
      // 4401/4403 (or 1008 policy violation) mean a bad token: retrying will not help quickly.
      if (ev.code === 4401 || ev.code === 4403 || ev.code === 1008) {
        this.setStatus("unauthorized");
        this.backoffMs = 5000;
      } else {
        this.setStatus("reconnecting");
      }
      this.scheduleReconnect();
    };
    ws.onerror = () => { /* onclose follows and handles it */ };
  }

  scheduleReconnect() {
    clearTimeout(this.retryTimer);
    this.retryTimer = setTimeout(() => this.connect(), this.backoffMs);
    this.backoffMs = Math.min(this.backoffMs * 2, 5000);
  }

  checkStale() {
    if (this.status === "connected" && performance.now() - this.lastMessageAt > 2000) this.setStatus("stale");
  }

  close() {
    this.closedByUs = true;
    clearTimeout(this.retryTimer);
    if (this.ws) this.ws.close();
  }
}
