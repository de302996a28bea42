// Wire shapes the viewer reads (see schemas/planning.py, schemas/forcemodel.py, api/routers/*).

export type Vec3 = [number, number, number];

export interface Profile {
  s_mm: number[];
  n_mN: number[];
  normal_force_mN_per_mm: number[];
}

export interface Segment {
  length_mm: number;
  curvature_per_mm: number;
  start_position_mm?: Vec3;
  start_tangent?: Vec3;
  bend_direction?: Vec3;
}

export interface Solution {
  index: number;
  found_at_s: number;
  iteration: number;
  objective: "force" | "length";
  segments: Segment[];
  points_mm: Vec3[];
  cost: { max_normal_force_mN_per_mm: number | null; length_mm: number; min_clearance_mm: number | null };
  profile: Profile | null;
}

export interface Progress {
  elapsed_s: number;
  iterations: number;
  restarts: number;
  solution_count: number;
  best_max_normal_force_mN_per_mm: number | null;
  best_length_mm: number | null;
}

export interface PlanOut {
  id: string;
  status: string;
  message: string;
  objective: "force" | "length";
  time_limit_s: number;
  anatomy_id: string | null;
  parameter_set: { ref?: string; id?: string } | null;
  progress: Progress | null;
  solution_count: number;
}

export interface StructureLink {
  name: string;
  role: "obstacle" | "boundary";
  triangle_count: number;
  bounds_mm: [Vec3, Vec3];
  mesh: string;
}

export interface Scene {
  plan_id: string;
  objective: "force" | "length";
  workspace: { min_mm: Vec3; max_mm: Vec3 };
  spheres: { center_mm: Vec3; radius_mm: number; name?: string | null }[];
  target: { position_mm: Vec3; approach_direction: Vec3 | null };
  insertion: { position_mm: Vec3; direction: Vec3 | null; max_angle_deg: number; candidates_mm: Vec3[]; entry_structure?: string | null };
  needle: { outer_diameter_mm: number; kappa_max_per_mm: number };
  shear_force_mN_per_mm: number | null;
  anatomy: { id: string; available: boolean; status?: string | null; structures: StructureLink[] } | null;
}

export interface ForceEvaluation {
  max_normal_force_mN_per_mm: number;
  insertion_force_mN: number;
  argmax_s_mm: number;
  total_length_mm: number;
  parameters: { kind: string; shear_force_mN_per_mm?: number | null };
  profile: Profile;
  parameter_set?: { ref?: string; id?: string } | null;
}
