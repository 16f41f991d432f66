// The upload screen's elements: the drop zone and pickers, the metadata CSV card, the
// resume offer, the file list with its rows, and files read from a drop. Buttons call
// the screen `s` (upload.js).

import { h, clear, fmtBytes, progressBar, stateBadge } from "./ui.js";
import { plural } from "./words.js";

/** The pickers, the drop zone and the CSV card's controls. */
export function buildPickers(s) {
  const pickFiles = (e, pathOf) => {
    s.addFiles([...e.target.files].map((f) => ({ file: f, path: pathOf(f) })));
    e.target.value = "";
  };
  const fileInput = h("input", { type: "file", multiple: true, accept: "image/*", id: "file-input", class: "sr-only", tabindex: "-1", "aria-label": "Survey photos",
    onchange: (e) => pickFiles(e, (f) => f.name) });
  const dirInput = h("input", { type: "file", multiple: true, webkitdirectory: "", id: "dir-input", class: "sr-only", tabindex: "-1", "aria-label": "A folder of survey photos",
    onchange: (e) => pickFiles(e, (f) => f.webkitRelativePath || f.name) });
  const csvInput = h("input", { type: "file", accept: ".csv,text/csv", id: "csv-input", class: "sr-only", tabindex: "-1", "aria-label": "Metadata CSV",
    onchange: (e) => { if (e.target.files[0]) s.setMetadata(e.target.files[0]); e.target.value = ""; } });
  const csvLabel = h("span", { class: "small muted", id: "csv-name" }, "None: site, depth and GPS can be added later.");
  const csvCheck = h("p", { class: "small", id: "csv-check", "aria-live": "polite", hidden: true });
  // Filled from the server's list of metadata columns (upload.js).
  const csvColumns = h("code", { id: "csv-columns" }, "…");
  // DeepSeagrass-style folders (ROOT/<Class>/*.jpg): offer the folder name as the tag.
  const folderTag = h("input", { type: "checkbox", id: "folder-tags", onchange: () => { s.folderTagTouched = true; } });
  const folderTagText = h("span", {}, "");
  const folderTagRow = h("label", { class: "inline-field small", for: "folder-tags", hidden: true, style: { marginTop: "10px" } }, folderTag, folderTagText);
  const drop = h("div", { class: "dropzone", id: "dropzone" },
    h("div", { class: "big" }, "Drop survey photos or a whole folder here"),
    h("p", { class: "muted" }, "JPEG, PNG or TIFF. Files are checked on the server: duplicates are recognised by content."),
    h("div", { class: "row", style: { justifyContent: "center", marginTop: "12px" } },
      h("button", { class: "btn", type: "button", onclick: () => fileInput.click() }, "Choose files…"),
      h("button", { class: "btn", type: "button", onclick: () => dirInput.click() }, "Choose folder…"),
    ),
    fileInput, dirInput,
  );
  drop.addEventListener("dragover", (e) => { e.preventDefault(); drop.classList.add("over"); });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", async (e) => {
    e.preventDefault();
    drop.classList.remove("over");
    const found = await filesFromDrop(e.dataTransfer);
    s.addFiles(found);
  });
  const csvCard = h("section", { class: "card", "aria-labelledby": "csv-title" },
    h("h2", { id: "csv-title" }, "Metadata CSV (optional)"),
    h("p", { class: "muted small" }, "Columns: ", csvColumns, ". Rows are matched by file name."),
    h("div", { class: "row" },
      h("button", { class: "btn small", type: "button", onclick: () => csvInput.click() }, "Choose CSV…"),
      csvInput, csvLabel),
    csvCheck,
    folderTagRow,
  );
  return { drop, csvCard, fileInput, dirInput, csvLabel, csvCheck, csvColumns, folderTag, folderTagText, folderTagRow };
}

/** The file list card: overall progress, the summary, the buttons and one row per file. */
export function buildFileList(s, project) {
  const listEl = h("div", { class: "upload-list", role: "list", "aria-label": "Files to upload" });
  const overallBar = progressBar(0, { big: true, label: "Overall upload progress" });
  const overallText = h("span", { class: "num small", id: "overall-text" }, "No files yet");
  const summary = h("p", { class: "small", id: "upload-summary", "aria-live": "polite" });
  const startBtn = h("button", { class: "btn primary", type: "button", id: "start-upload", disabled: true, onclick: () => s.start(false) }, "Upload");
  const retryBtn = h("button", { class: "btn", type: "button", id: "retry-failed", hidden: true, onclick: () => s.start(true) }, "Retry failed");
  // What comes next once the upload finished: upload.js fills it from the project's counts.
  const nextLink = h("a", { class: "btn primary", href: `#/p/${project.id}/gallery`, id: "to-gallery", hidden: true }, "Open the gallery →");
  const nextText = h("p", { class: "small", id: "upload-next", hidden: true });
  const clearBtn = h("button", { class: "btn ghost", type: "button", disabled: true, onclick: () => s.clearList() }, "Clear list");
  const card = h("section", { class: "card", style: { marginTop: "16px" }, "aria-labelledby": "queue-title" },
    h("div", { class: "row", style: { marginBottom: "12px" } },
      h("h2", { id: "queue-title", style: { margin: 0 } }, "Files"), h("span", { class: "spacer" }), clearBtn, retryBtn, startBtn, nextLink),
    h("div", { class: "overall", style: { marginBottom: "12px" } }, overallBar, overallText),
    summary,
    nextText,
    listEl,
  );
  return { card, listEl, overallBar, overallText, summary, startBtn, retryBtn, nextLink, nextText, clearBtn };
}

/** Give item `it` its row in the list: name, size, progress bar, state and why. */
export function addFileRow(it, listEl) {
  const base = it.path.split("/").pop();
  it.bar = progressBar(0, { label: `Upload progress of ${it.path}` });
  it.badge = h("span", {}, stateBadge(it.state));
  it.why = h("span", { class: "why" }, it.reason);
  it.row = h("div", { class: "upload-item", role: "listitem", "data-file": base },
    h("span", { class: "name", title: it.path }, it.path), h("span", { class: "muted small num" }, fmtBytes(it.file.size)), it.bar,
    h("span", { class: "row", style: { gap: "8px", flexWrap: "nowrap" } }, it.badge, it.why));
  listEl.append(it.row);
}

/** Show item `it` in `state` (its row, badge, reason and bar). */
export function showItemState(it, state, reason = "") {
  it.state = state;
  it.reason = reason;
  it.row.className = `upload-item ${state}`;
  clear(it.badge).append(stateBadge(state));
  it.why.textContent = reason;
  if (state === "stored" || state === "duplicate") it.bar.set(1, "ok");
  else if (state === "rejected" || state === "failed") it.bar.set(1, "bad");
}

/** Fill the offer to finish an unfinished upload `remembered` ({startedAt, folder}, counts `c`). */
export function showResumeOffer(s, resume, remembered, c) {
  clear(resume);
  resume.hidden = !remembered;
  if (!remembered) return;
  resume.append(
    h("h2", { id: "resume-title" }, "An upload did not finish"),
    h("p", { id: "resume-text" }, `Started ${new Date(remembered.startedAt).toLocaleString()}: ${c.sent} of ${plural(c.total, "file")} reached the server, ${c.unsent} did not${c.untagged ? `, ${c.untagged} still need their folder tag` : ""}. `,
      "Choose the same folder (or files) again to finish it: what was sent is not sent twice."),
    h("div", { class: "row" },
      h("button", { class: "btn primary", type: "button", id: "resume-choose", onclick: () => (remembered.folder ? s.ui.dirInput : s.ui.fileInput).click() }, remembered.folder ? "Choose the folder again…" : "Choose the files again…"),
      h("button", { class: "btn ghost", type: "button", id: "resume-forget", onclick: () => s.forgetRemembered() }, "Forget it")));
}

/** Files from a drop, walking dropped folders (webkitGetAsEntry) recursively. */
export async function filesFromDrop(dt) {
  const entries = [...(dt.items || [])].map((item) => item.webkitGetAsEntry?.()).filter(Boolean);
  if (!entries.length) return [...(dt.files || [])].map((f) => ({ file: f, path: f.name }));
  const out = [];
  const walk = async (entry, prefix) => {
    if (entry.isFile) {
      const file = await new Promise((res, rej) => entry.file(res, rej));
      out.push({ file, path: prefix + file.name });
    } else if (entry.isDirectory) {
      const reader = entry.createReader();
      for (;;) {
        const chunk = await new Promise((res, rej) => reader.readEntries(res, rej));
        if (!chunk.length) break;
        for (const child of chunk) await walk(child, `${prefix}${entry.name}/`);
      }
    }
  };
  for (const entry of entries) await walk(entry, "");
  return out;
}
