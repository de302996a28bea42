// Builds the viewer into api/static/viewer/ (committed): the API serves it with no npm at run time.
// The page HTML is rendered by api/routers/viewer.py from .vite/manifest.json.
// source-hash.txt records what the bundle was built from, so a test can tell a stale bundle.
import { createHash } from "node:crypto";
import { readdirSync, readFileSync, statSync, writeFileSync } from "node:fs";
import { join, relative } from "node:path";
import { defineConfig, type Plugin } from "vite";

const ROOT = import.meta.dirname;
const OUT = join(ROOT, "../api/static/viewer");

function files(dir: string): string[] {
  return readdirSync(dir).flatMap((name) => {
    const p = join(dir, name);
    return statSync(p).isDirectory() ? files(p) : [p];
  });
}

/** sha256 over (relative path, NUL, bytes, NUL) of src/**, package-lock.json, vite config, sorted. */
export function sourceHash(): string {
  const inputs = [...files(join(ROOT, "src")), join(ROOT, "package-lock.json"), join(ROOT, "vite.config.ts")]
    .map((p) => relative(ROOT, p).split("\\").join("/"))
    .sort();
  const h = createHash("sha256");
  for (const rel of inputs) {
    h.update(rel);
    h.update("\0");
    h.update(readFileSync(join(ROOT, rel)));
    h.update("\0");
  }
  return h.digest("hex");
}

function recordSourceHash(): Plugin {
  return {
    name: "capstan-source-hash",
    closeBundle() {
      writeFileSync(join(OUT, "source-hash.txt"), `${sourceHash()}\n`);
    },
  };
}

export default defineConfig({
  base: "./",
  publicDir: false,
  plugins: [recordSourceHash()],
  build: {
    outDir: OUT,
    emptyOutDir: true,
    manifest: true,
    target: "es2022",
    sourcemap: false,
    chunkSizeWarningLimit: 1024,
    rollupOptions: {
      input: "src/main.ts",
    },
  },
});
