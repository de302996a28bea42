// Builds the viewer into api/static/viewer/ (committed): the API serves it with no npm at run time.
// The page HTML is rendered by api/routers/viewer.py from .vite/manifest.json.
import { defineConfig } from "vite";

export default defineConfig({
  base: "./",
  publicDir: false,
  build: {
    outDir: "../api/static/viewer",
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
