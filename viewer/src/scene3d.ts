// The 3D view: anatomy (translucent, coloured by structure), spheres, target and entry, and needle paths as
// tubes whose vertex colours are f_perp along the path (dark = low, light = high).

import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";
import { STLLoader } from "three/addons/loaders/STLLoader.js";

import { colour, NO_FORCE_RGB } from "./colormap";
import type { Vec3 } from "./types";

const ROLE_STYLE = {
  obstacle: { colour: 0xc8553d, opacity: 0.25 },
  boundary: { colour: 0x5b8cc9, opacity: 0.08 },
} as const;

const RADIAL_SEGMENTS = 10;

export interface Layer {
  readonly opacity: number;
  setVisible(on: boolean): void;
  setOpacity(value: number): void;
}

export interface TubeStyle {
  emphasis: "best" | "selected" | "other";
}

interface Tube {
  mesh: THREE.Mesh<THREE.BufferGeometry, THREE.MeshBasicMaterial>;
  values: number[] | null;
  ringCount: number;
  points: Vec3[];
  radius: number;
  /** Cyan rim (a colour the heat map does not use) behind the best path: it is the darkest (lowest force) and must still stand out. */
  halo: THREE.Mesh<THREE.BufferGeometry, THREE.MeshBasicMaterial> | null;
}

export class SceneView {
  readonly available: boolean;
  readonly canvas: HTMLCanvasElement | null = null;
  private renderer: THREE.WebGLRenderer | null = null;
  private scene = new THREE.Scene();
  private camera = new THREE.PerspectiveCamera(40, 1, 0.1, 1e5);
  private controls: OrbitControls | null = null;
  private tubes = new Map<number, Tube>();
  private pending = false;
  private bounds = new THREE.Box3();
  private frames = 0;
  onPick: ((id: number) => void) | null = null;

  constructor(private readonly container: HTMLElement) {
    try {
      this.renderer = new THREE.WebGLRenderer({ antialias: true });
    } catch (err) {
      this.available = false;
      const msg = document.createElement("div");
      msg.className = "no-webgl";
      msg.textContent = "3D view unavailable: this browser has no WebGL. The plots on the right still work.";
      container.appendChild(msg);
      console.warn("WebGL unavailable", err);
      return;
    }
    this.available = true;
    const r = this.renderer;
    r.setPixelRatio(Math.min(2, window.devicePixelRatio || 1));
    r.setClearColor(0x8c939c, 1);
    this.canvas = r.domElement;
    this.canvas.className = "view3d";
    container.appendChild(this.canvas);
    this.camera.up.set(0, 0, 1);
    this.controls = new OrbitControls(this.camera, this.canvas);
    this.controls.enableDamping = false;
    this.controls.addEventListener("change", () => this.requestRender());
    this.scene.add(new THREE.AmbientLight(0xffffff, 1.6));
    const sun = new THREE.DirectionalLight(0xffffff, 1.8);
    sun.position.set(1, -1.5, 2);
    this.scene.add(sun);
    const fill = new THREE.DirectionalLight(0xffffff, 0.6);
    fill.position.set(-1, 1, -0.5);
    this.scene.add(fill);
    new ResizeObserver(() => this.resize()).observe(container);
    this.resize();
    this.installPicking();
  }

  get frameCount(): number {
    return this.frames;
  }

  private resize(): void {
    if (!this.renderer) return;
    const w = Math.max(1, this.container.clientWidth);
    const h = Math.max(1, this.container.clientHeight);
    this.renderer.setSize(w, h, true);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.requestRender();
  }

  requestRender(): void {
    if (!this.renderer || this.pending) return;
    this.pending = true;
    requestAnimationFrame(() => {
      this.pending = false;
      this.renderer?.render(this.scene, this.camera);
      this.frames += 1;
      this.container.dataset.frames = String(this.frames);
    });
  }

  /** Frame the camera on a box (workspace, anatomy, paths), looking from the front-left. */
  fit(min: Vec3, max: Vec3): void {
    this.bounds.set(new THREE.Vector3(...min), new THREE.Vector3(...max));
    const centre = this.bounds.getCenter(new THREE.Vector3());
    const size = this.bounds.getSize(new THREE.Vector3()).length() || 100;
    const dir = new THREE.Vector3(0.9, -1.6, 0.9).normalize();
    this.camera.position.copy(centre).addScaledVector(dir, size * 1.25);
    this.camera.near = size / 1000;
    this.camera.far = size * 20;
    this.camera.updateProjectionMatrix();
    if (this.controls) {
      this.controls.target.copy(centre);
      this.controls.update();
    }
    this.requestRender();
  }

  /** A translucent anatomy structure in ``colourHex`` (anatomyColours.ts); the handle lets the page show, hide and fade it. */
  addStl(buffer: ArrayBuffer, role: "obstacle" | "boundary", name: string, colourHex: number, opacity?: number): Layer {
    const geometry = new STLLoader().parse(buffer);
    geometry.computeVertexNormals();
    const style = ROLE_STYLE[role];
    const material = new THREE.MeshLambertMaterial({
      color: colourHex,
      transparent: true,
      opacity: opacity ?? style.opacity,
      depthWrite: false,
      side: THREE.DoubleSide,
    });
    const mesh = new THREE.Mesh(geometry, material);
    mesh.name = `structure:${name}`;
    mesh.renderOrder = role === "boundary" ? 2 : 1;
    this.scene.add(mesh);
    this.requestRender();
    return this.layer([mesh]);
  }

  addSpheres(spheres: { center_mm: Vec3; radius_mm: number }[]): Layer {
    const material = new THREE.MeshLambertMaterial({
      color: ROLE_STYLE.obstacle.colour,
      transparent: true,
      opacity: 0.4,
      depthWrite: false,
    });
    const meshes = spheres.map((s) => {
      const mesh = new THREE.Mesh(new THREE.SphereGeometry(s.radius_mm, 24, 16), material);
      mesh.position.set(...s.center_mm);
      mesh.renderOrder = 1;
      this.scene.add(mesh);
      return mesh;
    });
    this.requestRender();
    return this.layer(meshes);
  }

  private layer(meshes: THREE.Mesh<THREE.BufferGeometry, THREE.MeshLambertMaterial>[]): Layer {
    return {
      opacity: meshes[0]?.material.opacity ?? 0,
      setVisible: (on: boolean) => {
        for (const m of meshes) m.visible = on;
        this.requestRender();
      },
      setOpacity: (value: number) => {
        for (const m of meshes) m.material.opacity = value;
        this.requestRender();
      },
    };
  }

  addMarker(position: Vec3, colourHex: number, radius: number, name: string): void {
    const mesh = new THREE.Mesh(new THREE.SphereGeometry(radius, 20, 14), new THREE.MeshLambertMaterial({ color: colourHex }));
    mesh.position.set(...position);
    mesh.name = name;
    this.scene.add(mesh);
    this.requestRender();
  }

  /** An arrow from ``origin`` along the unit ``direction`` (the insertion direction). */
  addArrow(origin: Vec3, direction: Vec3, length: number, colourHex: number, name: string): void {
    const arrow = new THREE.ArrowHelper(new THREE.Vector3(...direction).normalize(), new THREE.Vector3(...origin), length, colourHex, 0.25 * length, 0.12 * length);
    arrow.name = name;
    this.scene.add(arrow);
    this.requestRender();
  }

  addBox(min: Vec3, max: Vec3): void {
    const box = new THREE.Box3(new THREE.Vector3(...min), new THREE.Vector3(...max));
    const helper = new THREE.Box3Helper(box, new THREE.Color(0xe6e9ee));
    this.scene.add(helper);
    this.requestRender();
  }

  /** Add or replace tube ``id`` along ``points``; ``values`` (f_perp per point) colour it. */
  setTube(id: number, points: Vec3[], values: number[] | null, radius: number, vmax: number): void {
    this.removeTube(id);
    if (points.length < 2) return;
    const geometry = tubeGeometry(points, radius);
    const mesh = new THREE.Mesh(geometry, new THREE.MeshBasicMaterial({ vertexColors: true }));
    mesh.userData.tubeId = id;
    const tube: Tube = { mesh, values, ringCount: points.length, points, radius, halo: null };
    this.tubes.set(id, tube);
    this.colourTube(tube, vmax);
    this.scene.add(mesh);
    this.requestRender();
  }

  removeTube(id: number): void {
    const old = this.tubes.get(id);
    if (!old) return;
    this.scene.remove(old.mesh);
    old.mesh.geometry.dispose();
    old.mesh.material.dispose();
    this.setHalo(old, false);
    this.tubes.delete(id);
  }

  recolour(vmax: number): void {
    for (const t of this.tubes.values()) this.colourTube(t, vmax);
    this.requestRender();
  }

  style(id: number, style: TubeStyle): void {
    const t = this.tubes.get(id);
    if (!t) return;
    const m = t.mesh.material;
    const opacity = style.emphasis === "best" ? 1 : style.emphasis === "selected" ? 0.9 : 0.45;
    m.transparent = opacity < 1;
    m.opacity = opacity;
    m.depthWrite = opacity === 1;
    m.needsUpdate = true;
    t.mesh.renderOrder = style.emphasis === "other" ? 3 : 4;
    this.setHalo(t, style.emphasis === "best");
    this.requestRender();
  }

  private setHalo(t: Tube, on: boolean): void {
    if (on && !t.halo) {
      const material = new THREE.MeshBasicMaterial({ color: 0x22d3ee, side: THREE.BackSide });
      t.halo = new THREE.Mesh(tubeGeometry(t.points, t.radius * 1.25), material);
      t.halo.renderOrder = 4;
      this.scene.add(t.halo);
    } else if (!on && t.halo) {
      this.scene.remove(t.halo);
      t.halo.geometry.dispose();
      t.halo.material.dispose();
      t.halo = null;
    }
  }

  private colourTube(t: Tube, vmax: number): void {
    const colours = new Float32Array(t.ringCount * RADIAL_SEGMENTS * 3);
    const c = new THREE.Color();
    for (let i = 0; i < t.ringCount; i++) {
      const v = t.values ? t.values[i] : NaN;
      const rgb = t.values ? colour(vmax > 0 ? v / vmax : 0) : NO_FORCE_RGB;
      c.setRGB(rgb[0], rgb[1], rgb[2], THREE.SRGBColorSpace);
      for (let j = 0; j < RADIAL_SEGMENTS; j++) {
        const o = (i * RADIAL_SEGMENTS + j) * 3;
        colours[o] = c.r;
        colours[o + 1] = c.g;
        colours[o + 2] = c.b;
      }
    }
    t.mesh.geometry.setAttribute("color", new THREE.BufferAttribute(colours, 3));
  }

  private installPicking(): void {
    if (!this.canvas) return;
    const canvas = this.canvas;
    const ray = new THREE.Raycaster();
    let down: [number, number] | null = null;
    canvas.addEventListener("pointerdown", (e) => (down = [e.clientX, e.clientY]));
    canvas.addEventListener("pointerup", (e) => {
      if (!down || Math.hypot(e.clientX - down[0], e.clientY - down[1]) > 4) return;
      const rect = canvas.getBoundingClientRect();
      const ndc = new THREE.Vector2(((e.clientX - rect.left) / rect.width) * 2 - 1, -((e.clientY - rect.top) / rect.height) * 2 + 1);
      ray.setFromCamera(ndc, this.camera);
      const hits = ray.intersectObjects([...this.tubes.values()].map((t) => t.mesh), false);
      if (hits.length && this.onPick) this.onPick(Number(hits[0].object.userData.tubeId));
    });
  }
}

/** Rings of RADIAL_SEGMENTS vertices around each point (frames by parallel transport). */
function tubeGeometry(points: Vec3[], radius: number): THREE.BufferGeometry {
  const n = points.length;
  const pos = new Float32Array(n * RADIAL_SEGMENTS * 3);
  const P = points.map((p) => new THREE.Vector3(...p));
  const tangent = (i: number) =>
    new THREE.Vector3().subVectors(P[Math.min(n - 1, i + 1)], P[Math.max(0, i - 1)]).normalize();
  let t = tangent(0);
  const seed = Math.abs(t.z) < 0.9 ? new THREE.Vector3(0, 0, 1) : new THREE.Vector3(1, 0, 0);
  let normal = new THREE.Vector3().crossVectors(t, seed).normalize();
  for (let i = 0; i < n; i++) {
    const ti = tangent(i);
    // Parallel transport: remove the new tangent's component, keep the twist-free normal.
    normal.addScaledVector(ti, -normal.dot(ti)).normalize();
    if (!Number.isFinite(normal.x) || normal.lengthSq() < 0.5) {
      normal = new THREE.Vector3().crossVectors(ti, seed).normalize();
    }
    t = ti;
    const binormal = new THREE.Vector3().crossVectors(t, normal);
    for (let j = 0; j < RADIAL_SEGMENTS; j++) {
      const a = (j / RADIAL_SEGMENTS) * Math.PI * 2;
      const o = (i * RADIAL_SEGMENTS + j) * 3;
      const cx = Math.cos(a) * radius;
      const cy = Math.sin(a) * radius;
      pos[o] = P[i].x + normal.x * cx + binormal.x * cy;
      pos[o + 1] = P[i].y + normal.y * cx + binormal.y * cy;
      pos[o + 2] = P[i].z + normal.z * cx + binormal.z * cy;
    }
  }
  const index: number[] = [];
  for (let i = 0; i < n - 1; i++) {
    for (let j = 0; j < RADIAL_SEGMENTS; j++) {
      const a = i * RADIAL_SEGMENTS + j;
      const b = i * RADIAL_SEGMENTS + ((j + 1) % RADIAL_SEGMENTS);
      const c = a + RADIAL_SEGMENTS;
      const d = b + RADIAL_SEGMENTS;
      index.push(a, b, c, b, d, c); // counter-clockwise seen from outside: normals point out
    }
  }
  const g = new THREE.BufferGeometry();
  g.setAttribute("position", new THREE.BufferAttribute(pos, 3));
  g.setIndex(index);
  g.computeBoundingSphere();
  return g;
}
