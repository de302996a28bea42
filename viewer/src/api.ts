// HTTP access for the viewer: API key handling, problem+json errors, and Server-Sent Events
// over fetch streaming (EventSource cannot send an Authorization header).

const KEY_STORAGE = "capstan.apiKey";

/** Path prefix in front of "/v1/" (non-empty behind a reverse proxy that mounts the API). */
export function apiRoot(): string {
  const p = window.location.pathname;
  const i = p.indexOf("/v1/");
  return i > 0 ? p.slice(0, i) : "";
}

/** Take `#key=...` out of the address bar (into this tab's session storage) on first load. */
export function captureKeyFromFragment(): void {
  const hash = window.location.hash.replace(/^#/, "");
  if (!hash) return;
  const params = new URLSearchParams(hash);
  const key = params.get("key");
  if (key) {
    sessionStorage.setItem(KEY_STORAGE, key.trim());
    params.delete("key");
    const rest = params.toString();
    history.replaceState(null, "", window.location.pathname + window.location.search + (rest ? `#${rest}` : ""));
  }
}

export function apiKey(): string | null {
  return sessionStorage.getItem(KEY_STORAGE);
}

export function setApiKey(key: string): void {
  sessionStorage.setItem(KEY_STORAGE, key.trim());
}

export class ApiError extends Error {
  readonly status: number;
  readonly problemType: string | null;
  constructor(status: number, message: string, problemType: string | null) {
    super(message);
    this.status = status;
    this.problemType = problemType;
  }
  get needsKey(): boolean {
    return this.status === 401;
  }
}

function authHeaders(extra: Record<string, string> = {}): Record<string, string> {
  const key = apiKey();
  return key ? { ...extra, Authorization: `Bearer ${key}` } : extra;
}

async function errorFrom(resp: Response): Promise<ApiError> {
  let detail = `${resp.status} ${resp.statusText}`;
  let type: string | null = null;
  try {
    const body = (await resp.json()) as { detail?: string; title?: string; type?: string };
    detail = body.detail || body.title || detail;
    type = body.type ?? null;
  } catch {
    /* not a problem document: keep the status line */
  }
  return new ApiError(resp.status, detail, type);
}

export async function request(path: string, init: RequestInit = {}): Promise<Response> {
  const headers = authHeaders((init.headers as Record<string, string> | undefined) ?? {});
  const resp = await fetch(apiRoot() + path, { ...init, headers, cache: "no-store" });
  if (!resp.ok) throw await errorFrom(resp);
  return resp;
}

export async function getJson<T>(path: string): Promise<T> {
  const resp = await request(path, { headers: { Accept: "application/json" } });
  return (await resp.json()) as T;
}

export async function postJson<T>(path: string, body: unknown): Promise<T> {
  const resp = await request(path, {
    method: "POST",
    headers: { "Content-Type": "application/json", Accept: "application/json" },
    body: JSON.stringify(body),
  });
  return (await resp.json()) as T;
}

/** Every item of a cursor-paginated collection ({items, next_cursor}). */
export async function getAll<T>(path: string, limit = 100): Promise<T[]> {
  const out: T[] = [];
  let cursor: string | null = null;
  for (;;) {
    const sep = path.includes("?") ? "&" : "?";
    const url: string = `${path}${sep}limit=${limit}${cursor !== null ? `&after=${encodeURIComponent(cursor)}` : ""}`;
    const page: { items: T[]; next_cursor: string | null } = await getJson(url);
    out.push(...page.items);
    if (!page.next_cursor) return out;
    cursor = page.next_cursor;
  }
}

export interface SseEvent {
  id: string | null;
  event: string;
  data: string;
}

/** Incremental text/event-stream parser (WHATWG HTML, "event stream interpretation"). */
export class SseParser {
  private buffer = "";
  private data: string[] = [];
  private event = "";
  private id: string | null = null;
  retryMs: number | null = null;

  feed(chunk: string, emit: (ev: SseEvent) => void): void {
    this.buffer += chunk;
    for (;;) {
      const m = /\r\n|\r|\n/.exec(this.buffer);
      if (!m) return;
      // A lone "\r" at the end of a chunk may be the first half of "\r\n": wait for more.
      if (m[0] === "\r" && m.index === this.buffer.length - 1) return;
      const line = this.buffer.slice(0, m.index);
      this.buffer = this.buffer.slice(m.index + m[0].length);
      this.line(line, emit);
    }
  }

  private line(line: string, emit: (ev: SseEvent) => void): void {
    if (line === "") {
      if (this.data.length) emit({ id: this.id, event: this.event || "message", data: this.data.join("\n") });
      this.data = [];
      this.event = "";
      return;
    }
    if (line.startsWith(":")) return;
    const colon = line.indexOf(":");
    const field = colon < 0 ? line : line.slice(0, colon);
    let value = colon < 0 ? "" : line.slice(colon + 1);
    if (value.startsWith(" ")) value = value.slice(1);
    if (field === "data") this.data.push(value);
    else if (field === "event") this.event = value;
    else if (field === "id" && !value.includes("\0")) this.id = value;
    else if (field === "retry" && /^\d+$/.test(value)) this.retryMs = Number(value);
  }
}

export type StreamState = "connecting" | "open" | "reconnecting" | "closed" | "failed";

export interface StreamOptions {
  onEvent: (ev: SseEvent) => void;
  onState: (state: StreamState, detail?: string) => void;
  /** True when this event ends the stream (the final status). */
  isFinal: (ev: SseEvent) => boolean;
  lastEventId?: string;
  signal?: AbortSignal;
}

const sleep = (ms: number) => new Promise<void>((resolve) => setTimeout(resolve, ms));

/** Follow an SSE endpoint until its final event, resuming with Last-Event-ID after drops. */
export async function followEvents(path: string, opts: StreamOptions): Promise<void> {
  let last = opts.lastEventId ?? null;
  let retryMs = 1000;
  let failures = 0;
  opts.onState("connecting");
  while (!opts.signal?.aborted) {
    try {
      const headers = authHeaders({ Accept: "text/event-stream" });
      if (last) headers["Last-Event-ID"] = last;
      const resp = await fetch(apiRoot() + path, { headers, signal: opts.signal, cache: "no-store" });
      if (!resp.ok) {
        const err = await errorFrom(resp);
        // Client errors will not heal by retrying (bad key, unknown plan); outages may.
        if (resp.status < 500 && resp.status !== 429) {
          opts.onState("failed", err.message);
          throw err;
        }
        throw new Error(err.message);
      }
      if (!resp.body) throw new Error("the event stream has no body");
      opts.onState("open");
      failures = 0;
      const parser = new SseParser();
      const reader = resp.body.pipeThrough(new TextDecoderStream()).getReader();
      let done = false;
      while (!done) {
        const r = await reader.read();
        if (r.done) break;
        parser.feed(r.value, (ev) => {
          if (ev.id) last = ev.id;
          opts.onEvent(ev);
          if (opts.isFinal(ev)) done = true;
        });
        if (parser.retryMs !== null) retryMs = parser.retryMs;
      }
      if (done) {
        await reader.cancel().catch(() => undefined);
        opts.onState("closed");
        return;
      }
    } catch (err) {
      if (opts.signal?.aborted) return;
      if (err instanceof ApiError) throw err;
      failures += 1;
    }
    opts.onState("reconnecting");
    await sleep(Math.min(30_000, retryMs * Math.max(1, failures)));
  }
}
