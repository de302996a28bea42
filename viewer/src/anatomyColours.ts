// Colours of anatomy structures by what they are, read from the structure's name: the
// conventions of anatomical drawings (arteries red, veins blue, airways pale teal, pleura and
// lung pink, tumours yellow-green, bone ivory), so a reader recognises a structure before
// reading the legend. A name that says nothing known keeps its role's colour.

export interface StructureStyle {
  /** What the name says the structure is ("artery", ...), or its role. */
  kind: string;
  colour: number;
}

const ROLE_COLOUR = { obstacle: 0xc8553d, boundary: 0x5b8cc9 } as const;

/** Checked in order; a word of the name matches a kind when it starts with one of its stems. */
const KINDS: { kind: string; stems: string[]; colour: number }[] = [
  { kind: "artery", stems: ["arter", "aort"], colour: 0xd1372e },
  { kind: "vein", stems: ["vein", "vena", "venous"], colour: 0x2f6fd6 },
  { kind: "vessel", stems: ["vessel", "vascul"], colour: 0xb04a8c },
  { kind: "airway", stems: ["airway", "bronch", "trache"], colour: 0x5fc8c0 },
  { kind: "tumour", stems: ["tumor", "tumour", "lesion", "nodule", "mass"], colour: 0x9acd32 },
  { kind: "pleura", stems: ["pleura", "lung"], colour: 0xe7a3b5 },
  { kind: "heart", stems: ["heart", "cardiac", "myocard"], colour: 0x8b1e2d },
  { kind: "bone", stems: ["bone", "rib", "spine", "vertebra", "sternum", "scapula", "clavicle"], colour: 0xe8dcb5 },
  { kind: "skin", stems: ["skin"], colour: 0xd9b38c },
];

export function structureStyle(name: string, role: "obstacle" | "boundary"): StructureStyle {
  const words = name.toLowerCase().split(/[^a-z]+/).filter((w) => w.length > 0);
  for (const k of KINDS) {
    if (words.some((w) => k.stems.some((stem) => w.startsWith(stem)))) return { kind: k.kind, colour: k.colour };
  }
  return { kind: role, colour: ROLE_COLOUR[role] };
}

export function hexColour(colour: number): string {
  return `#${colour.toString(16).padStart(6, "0")}`;
}
