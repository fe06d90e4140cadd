// The 3D view: the GLB's bones (colours from its materials), hover names, per-bone/finger toggles,
// joint markers with names, orbit controls, reset view, and a cursor linked to the slice views.
// The GLB is in metres in the result's frame (MRI: the input's RAS world); the scene keeps that frame.
import * as THREE from "three";
import { GLTFLoader } from "three/examples/jsm/loaders/GLTFLoader.js";
import { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";
import { BONES, FINGERS, JOINT_PREFIX, fingerOf } from "./bones.js";

export class BoneView {
  constructor(canvas, { tooltip, labelLayer, onPick, onJointMoved }) {
    this.canvas = canvas;
    this.tooltip = tooltip;
    this.labelLayer = labelLayer;
    this.onPick = onPick;
    this.onJointMoved = onJointMoved;
    this.editing = false; // joints can be dragged (in the plane through the joint facing the viewer)
    this.drag = null;
    this.renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(0x20262b);
    this.camera = new THREE.PerspectiveCamera(35, 4 / 3, 0.001, 10);
    this.controls = new OrbitControls(this.camera, canvas);
    this.controls.enableDamping = true;
    this.scene.add(new THREE.HemisphereLight(0xffffff, 0x404040, 2.2));
    const sun = new THREE.DirectionalLight(0xffffff, 1.6);
    sun.position.set(1, 2, 3);
    this.camera.add(sun);
    this.scene.add(this.camera);
    this.hand = null;
    this.meshes = [];
    this.jointMarkers = new THREE.Group();
    this.scene.add(this.jointMarkers);
    this.cursor = new THREE.Mesh(new THREE.SphereGeometry(1, 16, 12), new THREE.MeshBasicMaterial({ color: 0xffd400 }));
    this.cursor.visible = false;
    this.scene.add(this.cursor);
    this.raycaster = new THREE.Raycaster();
    this.showNames = false;
    this.labels = [];
    canvas.addEventListener("pointerdown", (e) => this.startDrag(e));
    canvas.addEventListener("pointermove", (e) => (this.drag ? this.moveDrag(e) : this.hover(e)));
    canvas.addEventListener("pointerup", (e) => this.endDrag(e));
    canvas.addEventListener("pointerleave", () => { this.tooltip.hidden = true; });
    canvas.addEventListener("dblclick", (e) => this.pick(e));
    new ResizeObserver(() => this.resize()).observe(canvas);
    this.resize();
    this.renderer.setAnimationLoop(() => this.frame());
  }

  resize() {
    const { clientWidth: w, clientHeight: h } = this.canvas;
    if (!w || !h) return;
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
  }

  /** Load a GLB; `frame` picks the initial view: "camera_mm" looks from the camera, else RAS (superior up). */
  async load(glbBytes, frame = "world_ras_mm") {
    this.frameName = frame;
    const gltf = await new GLTFLoader().parseAsync(glbBytes.buffer.slice(glbBytes.byteOffset, glbBytes.byteOffset + glbBytes.byteLength), "");
    if (this.hand) this.scene.remove(this.hand);
    this.jointMarkers.clear();
    this.hand = gltf.scene;
    this.scene.add(this.hand);
    this.hand.updateMatrixWorld(true);
    this.meshes = [];
    this.hand.traverse((o) => {
      if (o.isMesh && BONES.includes(o.name)) {
        o.frustumCulled = false;
        this.meshes.push(o);
      }
    });
    const box = new THREE.Box3();
    for (const m of this.meshes) {
      m.geometry.computeBoundingBox();
      box.union(m.geometry.boundingBox);
    }
    this.box = box;
    const size = box.getSize(new THREE.Vector3()).length();
    this.cursor.scale.setScalar(size * 0.012);
    const markerGeometry = new THREE.SphereGeometry(size * 0.008, 12, 8);
    const markerMaterial = new THREE.MeshBasicMaterial({ color: 0xffffff });
    this.labelLayer.replaceChildren();
    this.labels = [];
    this.hand.traverse((o) => {
      if (!o.name.startsWith(JOINT_PREFIX) || o.isMesh) return;
      const marker = new THREE.Mesh(markerGeometry, markerMaterial);
      marker.position.copy(o.getWorldPosition(new THREE.Vector3()));
      marker.name = o.name.slice(JOINT_PREFIX.length);
      this.jointMarkers.add(marker);
      const span = document.createElement("span");
      span.textContent = marker.name;
      this.labelLayer.append(span);
      this.labels.push({ span, marker });
    });
    this.resetView();
    return this.meshes.map((m) => ({ name: m.name, color: "#" + m.material.color.getHexString() }));
  }

  resetView() {
    if (!this.box) return;
    const centre = this.box.getCenter(new THREE.Vector3());
    const radius = this.box.getSize(new THREE.Vector3()).length() / 2;
    const distance = radius / Math.sin((this.camera.fov * Math.PI) / 360);
    const fromCamera = this.frameName === "camera_mm"; // x right, y down, z forward: look along +z
    const direction = fromCamera ? new THREE.Vector3(0, 0, -1) : new THREE.Vector3(0.2, -1, 0.5).normalize();
    this.camera.position.copy(centre).add(direction.multiplyScalar(distance * 0.8));
    if (fromCamera) this.camera.up.set(0, -1, 0);
    else this.camera.up.set(0, 0, 1);
    this.camera.near = distance / 100;
    this.camera.far = distance * 10;
    this.camera.updateProjectionMatrix();
    this.controls.target.copy(centre);
    this.controls.update();
  }

  setBoneVisible(name, visible) {
    for (const m of this.meshes) if (m.name === name) m.visible = visible;
  }

  setJointsVisible(visible) { this.jointMarkers.visible = visible; }

  setNamesVisible(visible) { this.showNames = visible; }

  /** Show the linked cursor at a world point in millimetres (null hides it). */
  setCursorMm(p) {
    this.cursor.visible = Boolean(p);
    if (p) this.cursor.position.set(p[0] / 1000, p[1] / 1000, p[2] / 1000);
  }

  intersect(event) {
    const r = this.canvas.getBoundingClientRect();
    const ndc = new THREE.Vector2(((event.clientX - r.left) / r.width) * 2 - 1, -((event.clientY - r.top) / r.height) * 2 + 1);
    this.raycaster.setFromCamera(ndc, this.camera);
    const targets = [...this.meshes.filter((m) => m.visible), ...(this.jointMarkers.visible ? this.jointMarkers.children : [])];
    return this.raycaster.intersectObjects(targets, false)[0];
  }

  hover(event) {
    const hit = this.intersect(event);
    if (!hit) { this.tooltip.hidden = true; return; }
    const isJoint = hit.object.parent === this.jointMarkers;
    const name = hit.object.name;
    this.tooltip.textContent = isJoint ? `joint ${name}` : `${name} (${FINGERS[fingerOf(name)]})`;
    const r = this.canvas.getBoundingClientRect();
    this.tooltip.style.left = `${event.clientX - r.left + 12}px`;
    this.tooltip.style.top = `${event.clientY - r.top + 12}px`;
    this.tooltip.hidden = false;
  }

  setEditing(on) { this.editing = on; }

  /** The page position (client px) of a joint marker, or null: for tests and tools. */
  screenOfJoint(name) {
    const marker = this.jointMarkers.children.find((m) => m.name === name);
    if (!marker) return null;
    const p = marker.position.clone().project(this.camera);
    const r = this.canvas.getBoundingClientRect();
    return [r.left + ((p.x + 1) / 2) * r.width, r.top + ((1 - p.y) / 2) * r.height];
  }

  startDrag(event) {
    if (!this.editing || event.button !== 0 || !this.jointMarkers.visible) return;
    const hit = this.intersect(event);
    if (!hit || hit.object.parent !== this.jointMarkers) return;
    const normal = this.camera.getWorldDirection(new THREE.Vector3());
    this.drag = { marker: hit.object, plane: new THREE.Plane().setFromNormalAndCoplanarPoint(normal, hit.object.position) };
    this.controls.enabled = false;
    this.canvas.setPointerCapture(event.pointerId);
    event.preventDefault();
  }

  moveDrag(event) {
    const r = this.canvas.getBoundingClientRect();
    const ndc = new THREE.Vector2(((event.clientX - r.left) / r.width) * 2 - 1, -((event.clientY - r.top) / r.height) * 2 + 1);
    this.raycaster.setFromCamera(ndc, this.camera);
    const point = this.raycaster.ray.intersectPlane(this.drag.plane, new THREE.Vector3());
    if (point) this.drag.marker.position.copy(point);
  }

  endDrag() {
    if (!this.drag) return;
    const { marker } = this.drag;
    this.drag = null;
    this.controls.enabled = true;
    this.onJointMoved?.(marker.name, marker.position.toArray().map((v) => v * 1000));
  }

  pick(event) {
    const hit = this.intersect(event);
    if (hit && this.onPick) this.onPick(hit.point.toArray().map((v) => v * 1000));
  }

  frame() {
    this.controls.update();
    this.renderer.render(this.scene, this.camera);
    const w = this.canvas.clientWidth, h = this.canvas.clientHeight;
    const show = this.showNames && this.jointMarkers.visible;
    for (const { span, marker } of this.labels) {
      span.hidden = !show;
      if (!show) continue;
      const p = marker.position.clone().project(this.camera);
      span.style.left = `${((p.x + 1) / 2) * w}px`;
      span.style.top = `${((1 - p.y) / 2) * h}px`;
    }
  }
}
