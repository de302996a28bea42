// Entry point: the server renders an empty page whose body says which view to run.

import "./style.css";

import { captureKeyFromFragment } from "./api";
import { ForcePage } from "./forcePage";
import { PlanPage } from "./planPage";

captureKeyFromFragment();
const page = document.body.dataset.page;
if (page === "plan" && document.body.dataset.planId) {
  void new PlanPage(document.body.dataset.planId).start();
} else if (page === "force-profile") {
  new ForcePage().start();
} else {
  document.body.textContent = "Unknown viewer page.";
}
